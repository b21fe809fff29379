"""``confidence``: keep the frames whose correlation has one clear peak.

The ratio is :func:`~torchdoa.functional.itd.peak_ratio` of the frame's correlation
(GCC-PHAT unless ``confidence_timing`` says otherwise): the peak's height over its
strongest rival, 1 for two equal peaks. With ``confidence_timing`` equal to the
pipeline's timing it is the ``confidence`` column of the track; it is a selector of
its own (not the timing method's) so that the grid's counts of every selector stay
the same for every timing method.
"""
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.itd import SCOT_WIDTH, gcc_from_spectra, lagged_products, peak_ratio
from .base import Selector

CONFIDENCE_TIMINGS = ("xcorr", "cc", "phat", "scot")


class ConfidenceSelector(Selector):
    name = "confidence"
    needs_spectra = True
    options = ("confidence_timing", "scot_width")

    def __init__(self, geometry: FrameGeometry, confidence_timing: str = "phat",
                 scot_width: int = SCOT_WIDTH):
        super().__init__(geometry)
        if confidence_timing not in CONFIDENCE_TIMINGS:
            raise ValueError(f"confidence_timing must be one of {CONFIDENCE_TIMINGS}, got "
                             f"{confidence_timing!r}")
        self.timing = confidence_timing
        self.max_lag = int(geometry.max_lag)
        self.scot_width = int(scot_width)

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        if self.timing == "xcorr":
            corr = lagged_products(frames, self.max_lag)
        else:
            corr = gcc_from_spectra(spectra, basis, self.timing, self.scot_width)
        return peak_ratio(corr).unsqueeze(-1)
