"""``noise_subtracted_phat``: PHAT of the cross-spectrum less the noise's,
``G - N_lr`` (:func:`torchdoa.functional.noise.noise_subtracted_phat`)."""
from torch import Tensor

from ..functional.noise import noise_subtracted_phat
from .noise import NoiseAware


class NoiseSubtractedPHAT(NoiseAware):
    name = "noise_subtracted_phat"

    def weigh(self, spectra: Tensor, noise: Tensor, basis: Tensor) -> Tensor:
        return noise_subtracted_phat(spectra, noise, basis)
