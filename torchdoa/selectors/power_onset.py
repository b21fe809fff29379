"""``po``: the power onset of Eq. 9, the frame's mean power over the previous frame's."""
from torch import Tensor

from ..functional.voice import frame_power
from .base import Selector, onset_with_previous


class PowerOnset(Selector):
    name = "po"
    needs_previous = True

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        return frame_power(frames).unsqueeze(-1)

    def ratio(self, scores: Tensor, previous: Tensor, has_previous: Tensor,
              starts: Tensor) -> Tensor:
        return onset_with_previous(scores[..., 0], previous[..., 0], has_previous)
