"""``phat_beta``: GCC with ``psi = |G_xy|^-beta`` per frequency band (``beta = 0`` is
``cc``, 1 is ``phat``); the exponents are what gradient tuning learns."""
from typing import Sequence

import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.itd import gcc_from_spectra
from .base import Weighting


class PHATBeta(Weighting):
    name = "phat_beta"
    options = ("phat_beta",)

    def __init__(self, geometry: FrameGeometry, phat_beta: Sequence[float] = ()):
        super().__init__(geometry)
        if len(phat_beta) == 0:
            raise ValueError("timing phat_beta needs its band exponents phat_beta (a list)")
        self.register_buffer("beta", torch.tensor([float(b) for b in phat_beta], dtype=torch.float64),
                             persistent=False)

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        return gcc_from_spectra(spectra, basis, "phat_beta", beta=self.beta)
