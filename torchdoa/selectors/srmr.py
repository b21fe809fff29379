"""``srmr``: the paper's Hilbert-envelope speech-to-reverberation modulation ratio of
the frame (Eq. 10), from the even bins of the GCC's zero-padded spectra."""
import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.voice import band_ratio, mono_mix, srmr_band_energies_from_spectrum, srmr_spectral_kernels
from .base import Selector


class SRMR(Selector):
    name = "srmr"
    needs_spectra = True

    def __init__(self, geometry: FrameGeometry):
        super().__init__(geometry)
        self.register_buffer("kernels", srmr_spectral_kernels(geometry.frame_length,
                                                               geometry.sample_rate, torch.float64),
                             persistent=False)

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        length = frames.size(-1)
        # Even bins of the 2L-point spectra are the L-point spectrum.
        even = spectra[..., ::2][..., : length // 2 + 1]
        mono_even = 0.5 * (even[..., 0, :, :] + even[..., 1, :, :])
        mono_spec = torch.complex(mono_even[..., 0, :], mono_even[..., 1, :])
        energies = srmr_band_energies_from_spectrum(mono_mix(frames), mono_spec,
                                                    self.kernels.to(frames.dtype))
        return band_ratio(energies).unsqueeze(-1)
