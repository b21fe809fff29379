"""Integration over frames: ``<timing>+integrated``, a timing method's correlations
summed over consecutive frames before the peak is picked.

``S_t = a S_(t-1) + (1 - a) w_t c_t / max|c_t|`` with ``c_t`` the frame's own
correlation, ``w_t = 1 - 1 / peak_ratio(c_t)`` its confidence (0 for two equal peaks,
towards 1 for one clear peak) and ``a = exp(-hop / integrate_tc_s)``: a talker who
stays in place gets a sharper peak with every confident frame, and an ambiguous frame
adds almost nothing. The ITD is the peak of ``S_t``; the frame's own is the base
timing's (run it beside, e.g. in ``compare --weightings``). The state is the base's
(when it has one) followed by ``S`` over the ``2K + 1`` lags.
"""
import math
from typing import Tuple, Type

import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.itd import peak_ratio
from ..functional.noise import decayed_sums
from .base import Weighting, Wrapped, wrapped


class Integrated(Wrapped):
    """Base of the integrated timings; :func:`integrated` makes one per timing."""

    stateful = True

    def __init__(self, geometry: FrameGeometry, integrate_tc_s: float = 1.0, **base_options):
        super().__init__(geometry, **base_options)
        hop_s = geometry.hop / float(geometry.sample_rate)
        self.register_buffer("decay", torch.tensor(math.exp(-hop_s / integrate_tc_s),
                                                   dtype=torch.float64), persistent=False)

    def state_width(self) -> int:
        return self.base_width + 2 * self.max_lag + 1

    def sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                 state: Tensor) -> Tuple[Tensor, Tensor]:
        corr, carried = self.base_sequence(frames, spectra, basis, state.narrow(-1, 0, self.base_width))
        confidence = 1.0 - 1.0 / peak_ratio(corr)
        scale = corr.abs().amax(-1, keepdim=True) + 1e-12
        summed = decayed_sums(corr * (confidence.unsqueeze(-1) / scale),
                              torch.ones_like(confidence), self.decay,
                              state.narrow(-1, self.base_width, 2 * self.max_lag + 1))
        return summed, torch.cat([carried, summed], -1)


def integrated(base: Type[Weighting]) -> Type[Weighting]:
    """The timing ``<base.name>+integrated`` (module docstring)."""
    return wrapped(Integrated, base, f"{base.name}+integrated", ("integrate_tc_s",),
                   f"``{base.name}`` integrated over frames (module docstring).",
                   f"{base.__name__}Integrated")
