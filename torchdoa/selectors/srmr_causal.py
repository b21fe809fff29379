"""``srmr_causal``: the SRMR of the ``history_s`` seconds up to the frame's last sample,
so the 4 Hz band is resolved at short frames and the decision still comes at the
frame's end."""
import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.voice import band_ratio, srmr_band_energies, srmr_spectral_kernels
from .base import Selector


class CausalSRMR(Selector):
    name = "srmr_causal"
    needs_history = True

    def __init__(self, geometry: FrameGeometry):
        super().__init__(geometry)
        self.register_buffer("history_kernels", srmr_spectral_kernels(
            geometry.history_length, geometry.sample_rate, torch.float64), persistent=False)

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        energies = srmr_band_energies(history, float(self.sample_rate),
                                      self.history_kernels.to(history.dtype))
        return band_ratio(energies).unsqueeze(-1)
