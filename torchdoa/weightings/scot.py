"""``scot``: GCC with the smoothed coherence transform (Eq. 6), the auto-spectra
smoothed over ``2 scot_width + 1`` bins."""
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.itd import SCOT_WIDTH, gcc_from_spectra
from .base import Weighting


class SCOT(Weighting):
    name = "scot"
    options = ("scot_width",)

    def __init__(self, geometry: FrameGeometry, scot_width: int = SCOT_WIDTH):
        super().__init__(geometry)
        self.scot_width = int(scot_width)

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        return gcc_from_spectra(spectra, basis, "scot", self.scot_width)
