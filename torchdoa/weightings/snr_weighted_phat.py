"""``snr_weighted_phat``: PHAT times a Wiener-like gain ``max(1 - beta / gamma, floor)`` of
each bin's a-posteriori SNR (:func:`torchdoa.functional.noise.snr_weighted_phat`)."""
import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.noise import snr_weighted_phat
from .noise import NOISE_OPTIONS, NoiseAware


class SNRWeightedPHAT(NoiseAware):
    name = "snr_weighted_phat"
    options = NOISE_OPTIONS + ("snr_floor", "snr_oversubtraction")

    def __init__(self, geometry: FrameGeometry, snr_floor: float = 0.0,
                 snr_oversubtraction: float = 3.0, **noise_options):
        super().__init__(geometry, **noise_options)
        self.register_buffer("floor", torch.tensor(float(snr_floor), dtype=torch.float64),
                             persistent=False)
        self.register_buffer("oversubtraction", torch.tensor(float(snr_oversubtraction),
                                                             dtype=torch.float64),
                             persistent=False)

    def weigh(self, spectra: Tensor, noise: Tensor, basis: Tensor) -> Tensor:
        return snr_weighted_phat(spectra, noise, basis, self.floor, self.oversubtraction)
