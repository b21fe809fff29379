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
from typing import List, Tuple

from torch import Tensor, nn

from ..functional.framing import FrameGeometry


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
