"""What every timing method is: an ``nn.Module`` giving each frame's correlation over the
lags ``-K..K``, whose parabola-refined peak is the ITD.

A stateless method implements :meth:`Weighting.correlation`, one frame at a time in
any order. A **stateful** one (``stateful = True``, e.g. a weighting that learns the
noise from past frames) implements :meth:`Weighting.sequence` instead: consecutive
frames continuing from the ``(..., R)`` state carried after the frame before them, and
each frame's carried state after it. That state is all a stream keeps between chunks,
as a selector's previous row is; a new stream starts from zeros.

A subclass declares whether it needs the two channels' spectra and which
:class:`~torchdoa.io.config.Params` fields it takes as constructor options;
:func:`torchdoa.weightings.register_weighting` makes it known by name.
"""
from typing import Dict, List, Tuple, Type

from torch import Tensor, nn

from ..functional.framing import FrameGeometry
from ..functional.itd import peak_ratio


class Weighting(nn.Module):
    """Base class of timing methods (see the module docstring)."""

    name: str = ""
    needs_spectra: bool = True
    stateful: bool = False
    # Built with a trained ``model`` keyword (e.g. one trained per fold) when one is given.
    needs_model: bool = False
    options: Tuple[str, ...] = ()

    def __init__(self, geometry: FrameGeometry):
        super().__init__()
        self.max_lag = int(geometry.max_lag)
        self.frame_length = int(geometry.frame_length)

    def state_width(self) -> int:
        """``R``, the length of the state carried from frame to frame (0: stateless)."""
        return 0

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        """``(..., frames, 2, L) -> (..., frames, 2K + 1)``, index ``i`` is lag ``i - K``.

        ``spectra``: ``(..., frames, 2, 2, L + 1)`` (empty unless needed); ``basis``:
        ``(2, L + 1, 2K + 1)`` of :func:`torchdoa.functional.itd.lag_basis`.
        """
        raise NotImplementedError

    def sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                 state: Tensor) -> Tuple[Tensor, Tensor]:
        """Consecutive frames' correlations continuing from ``state`` ``(..., R)``:
        ``(..., frames, 2, L)`` -> ``(..., frames, 2K + 1)`` and the ``(..., frames, R)``
        state carried after each frame. A stateless method ignores the state."""
        shape: List[int] = list(frames.shape[:-2])
        return self.correlation(frames, spectra, basis), frames.new_zeros(shape + [0])

    def scored_sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                        state: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """:meth:`sequence` and each frame's ``(..., frames)`` confidence, the track's
        ``confidence`` column: the peak ratio
        (:func:`~torchdoa.functional.itd.peak_ratio`) of the correlation, unless the
        method reads it elsewhere (a switch between two correlations may report the
        ratio of one of them on every frame)."""
        corr, carried = self.sequence(frames, spectra, basis, state)
        return corr, peak_ratio(corr), carried


class Wrapped(Weighting):
    """A timing built on another (``base_class``, e.g. ``<timing>+integrated``,
    ``phat_or_<timing>``): the base is built with the options the wrapper does not take
    itself, and its state is carried first in the wrapper's."""

    base_class: Type[Weighting] = Weighting

    def __init__(self, geometry: FrameGeometry, **base_options):
        super().__init__(geometry)
        self.base = self.base_class(geometry, **base_options)
        self.base_stateful = bool(self.base_class.stateful)
        self.base_width = int(self.base.state_width())

    def base_sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                      state: Tensor) -> Tuple[Tensor, Tensor]:
        """The base's correlations and its carried ``(..., frames, base_width)`` state,
        from the base's own ``(..., base_width)`` part of the state."""
        if self.base_stateful:
            return self.base.sequence(frames, spectra, basis, state)
        corr = self.base.correlation(frames, spectra, basis)
        return corr, corr.new_zeros(corr.shape[:-1] + (0,))


def wrapped(wrapper: Type[Wrapped], base: Type[Weighting], name: str, options: Tuple[str, ...],
            doc: str, class_name: str, **attrs) -> Type[Weighting]:
    """The class ``class_name`` of ``wrapper`` over ``base``, the timing called ``name``,
    taking the base's options and ``options``; ``attrs`` override the rest (the base's
    ``needs_spectra`` and ``needs_model`` by default)."""
    body: Dict[str, object] = {"name": name, "base_class": base, "needs_spectra": base.needs_spectra,
                               "needs_model": base.needs_model,
                               "options": tuple(dict.fromkeys(base.options + tuple(options))),
                               "__doc__": doc}
    body.update(attrs)
    return type(class_name, (wrapper,), body)
