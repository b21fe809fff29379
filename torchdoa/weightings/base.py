"""What every timing method is: an ``nn.Module`` giving each frame's correlation over the
lags ``-K..K``, whose parabola-refined peak is the ITD.

A subclass declares whether it needs the two channels' spectra and which
:class:`~torchdoa.io.config.Params` fields it takes as constructor options;
:func:`torchdoa.weightings.register_weighting` makes it known by name.
"""
from typing import Tuple

from torch import Tensor, nn

from ..functional.framing import FrameGeometry


class Weighting(nn.Module):
    """Base class of timing methods (see the module docstring)."""

    name: str = ""
    needs_spectra: bool = True
    options: Tuple[str, ...] = ()

    def __init__(self, geometry: FrameGeometry):
        super().__init__()
        self.max_lag = int(geometry.max_lag)

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        """``(..., frames, 2, L) -> (..., frames, 2K + 1)``, index ``i`` is lag ``i - K``.

        ``spectra``: ``(..., frames, 2, 2, L + 1)`` (empty unless needed); ``basis``:
        ``(2, L + 1, 2K + 1)`` of :func:`torchdoa.functional.itd.lag_basis`.
        """
        raise NotImplementedError
