"""``cc``: GCC without weighting, ``psi = 1`` (Eq. 4)."""
from torch import Tensor

from ..functional.itd import gcc_from_spectra
from .base import Weighting


class PlainGCC(Weighting):
    name = "cc"

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        return gcc_from_spectra(spectra, basis, "cc")
