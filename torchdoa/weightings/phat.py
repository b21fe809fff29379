"""``phat``: GCC with the phase transform, ``psi = 1 / |G_xy|`` (Eq. 5)."""
from torch import Tensor

from ..functional.itd import gcc_from_spectra
from .base import Weighting


class PHAT(Weighting):
    name = "phat"

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        return gcc_from_spectra(spectra, basis, "phat")
