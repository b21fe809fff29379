"""``po_literal``: Eq. 9 read literally, the mean of sample-wise power ratios against the
previous frame (large and erratic; an option only)."""
import torch
from torch import Tensor

from ..functional.voice import EPS, mono_mix
from .base import Selector


class LiteralPowerOnset(Selector):
    name = "po_literal"
    needs_previous = True

    def __init__(self, geometry):
        super().__init__(geometry)
        self.eps = EPS

    def width(self) -> int:
        return self.frame_length

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        return mono_mix(frames).square()

    def ratio(self, scores: Tensor, previous: Tensor, has_previous: Tensor,
              starts: Tensor) -> Tensor:
        sq = torch.cat([previous.unsqueeze(-2), scores], -2)
        ratio = (sq[..., 1:, :] / (sq[..., :-1, :] + self.eps)).mean(-1)
        first = torch.arange(ratio.size(-1), device=ratio.device) == 0
        return torch.where(first & ~has_previous, torch.ones_like(ratio), ratio)
