"""What the noise-aware weightings share: the causal noise estimate of
:func:`torchdoa.functional.noise.track_noise` carried as their stream state.

A subclass names its options and implements :meth:`NoiseAware.weigh`, the
correlation of frames given the noise estimate before each of them.
"""
import math
from typing import Tuple

import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.noise import noise_state_width, track_noise
from .base import Weighting

NOISE_OPTIONS = ("noise_tc_s", "noise_window_s", "noise_margin")


class NoiseAware(Weighting):
    """A stateful weighting of GCC by the noise heard in earlier frames.

    Args:
        noise_tc_s: time constant of the noise average, in seconds of noise frames.
        noise_window_s: length of the minimum-statistics window, in seconds.
        noise_margin: a frame counts as noise up to this factor above the window's
            lowest frame power.
    """

    stateful = True
    options = NOISE_OPTIONS

    def __init__(self, geometry: FrameGeometry, noise_tc_s: float = 1.0,
                 noise_window_s: float = 2.0, noise_margin: float = 1.5):
        super().__init__(geometry)
        hop_s = geometry.hop / float(geometry.sample_rate)
        self.window = max(1, int(round(noise_window_s / hop_s)))
        self.margin = float(noise_margin)
        self.bins = int(geometry.frame_length) + 1
        self.register_buffer("decay", torch.tensor(math.exp(-hop_s / noise_tc_s),
                                                   dtype=torch.float64), persistent=False)

    def state_width(self) -> int:
        return noise_state_width(self.bins, self.window)

    def weigh(self, spectra: Tensor, noise: Tensor, basis: Tensor) -> Tensor:
        """``(..., frames, 2, 2, bins)`` spectra and ``(..., frames, 4 bins)`` noise
        estimates -> ``(..., frames, 2K + 1)``."""
        raise NotImplementedError

    def estimate(self, frames: Tensor, spectra: Tensor, state: Tensor) -> Tuple[Tensor, Tensor]:
        """The ``(..., frames, 4 bins)`` noise estimate before each frame and the
        ``(..., frames, R)`` state after it (:func:`~torchdoa.functional.noise.track_noise`
        with this weighting's options)."""
        return track_noise(frames, spectra, state, self.decay, self.margin, self.bins, self.window)

    def sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                 state: Tensor) -> Tuple[Tensor, Tensor]:
        noise, carried = self.estimate(frames, spectra, state)
        return self.weigh(spectra, noise, basis), carried
