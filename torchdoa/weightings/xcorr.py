"""``xcorr``: the time-domain cross-correlation (Eq. 2), no spectra needed."""
from torch import Tensor

from ..functional.itd import lagged_products
from .base import Weighting


class CrossCorrelation(Weighting):
    name = "xcorr"
    needs_spectra = False

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        return lagged_products(frames, self.max_lag)
