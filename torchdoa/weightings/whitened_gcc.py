"""``whitened_gcc``: the matched filter of a source in the noise estimated so far,
``|a^H N^-1 x|^2 / a^H N^-1 a`` over the lags
(:func:`torchdoa.functional.noise.whitened_gcc`)."""
import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.noise import whitened_gcc
from .noise import NOISE_OPTIONS, NoiseAware


class WhitenedGCC(NoiseAware):
    name = "whitened_gcc"
    options = NOISE_OPTIONS + ("whiten_loading",)

    def __init__(self, geometry: FrameGeometry, whiten_loading: float = 0.01,
                 **noise_options):
        super().__init__(geometry, **noise_options)
        self.register_buffer("loading", torch.tensor(float(whiten_loading), dtype=torch.float64),
                             persistent=False)

    def weigh(self, spectra: Tensor, noise: Tensor, basis: Tensor) -> Tensor:
        return whitened_gcc(spectra, noise, basis, self.loading)
