"""``confidence``: keep the frames whose correlation has one clear peak.

The ratio is :func:`~torchdoa.functional.itd.peak_ratio` of the frame's correlation
(GCC-PHAT unless ``confidence_timing`` says otherwise): the peak's height over its
strongest rival, 1 for two equal peaks. With one of the four fixed correlations the
ratio does not depend on the pipeline's timing method, so the grid shares one
selection across every timing of its space.

``confidence_timing = "own"`` reads the timing method's own correlation instead (the
track's ``confidence`` column): a learned or noise-aware weighting can put a confident
peak where PHAT's is not, and the other way round. The selector cannot compute that
correlation itself; its row is a placeholder that the frame model fills with the
timing's peak ratio (:meth:`~torchdoa.selectors.base.Selector.with_timing_confidence`),
so the selection depends on the timing: the grid then takes one timing at a time.
"""
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.itd import SCOT_WIDTH, gcc_from_spectra, lagged_products, peak_ratio
from .base import Selector

CONFIDENCE_TIMINGS = ("xcorr", "cc", "phat", "scot")
OWN_TIMING = "own"  # confidence_timing: the pipeline's own timing method


class ConfidenceSelector(Selector):
    name = "confidence"
    needs_spectra = True
    options = ("confidence_timing", "scot_width")

    def __init__(self, geometry: FrameGeometry, confidence_timing: str = "phat",
                 scot_width: int = SCOT_WIDTH):
        super().__init__(geometry)
        check_confidence_timing(confidence_timing)
        self.timing = confidence_timing
        self.own = confidence_timing == OWN_TIMING
        self.max_lag = int(geometry.max_lag)
        self.scot_width = int(scot_width)

    def reads_timing_confidence(self) -> bool:
        return self.own

    def with_timing_confidence(self, scores: Tensor, confidence: Tensor) -> Tensor:
        if not self.own:
            return scores
        return confidence.to(scores.dtype).unsqueeze(-1)

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        if self.own:  # filled in by the frame model (module docstring)
            return frames.new_zeros(list(frames.shape[:-2]) + [1])
        if self.timing == "xcorr":
            corr = lagged_products(frames, self.max_lag)
        else:
            corr = gcc_from_spectra(spectra, basis, self.timing, self.scot_width)
        return peak_ratio(corr).unsqueeze(-1)


def check_confidence_timing(name: str) -> None:
    """A clear error unless ``name`` is a correlation the confidence can read."""
    if name not in CONFIDENCE_TIMINGS + (OWN_TIMING,):
        raise ValueError(f"confidence_timing must be one of {CONFIDENCE_TIMINGS + (OWN_TIMING,)} "
                         f"('{OWN_TIMING}': the pipeline's timing method), got {name!r}")
