"""Framing of stereo audio into rectangular, possibly overlapping frames.

Frame length ``L = round(frame_s * fs)``, hop ``H = max(1, round(step * L))``
(Python's round half to even); frames start at ``0, H, 2H, ...`` while the whole
frame fits, and a frame's time is its centre ``(start + L / 2) / fs``.
"""
from dataclasses import dataclass
from typing import Tuple

import torch
from torch import Tensor


def frame_geometry(frame_s: float, step: float, sample_rate: float) -> Tuple[int, int]:
    """Frame length and hop in samples for a frame size in seconds and a step fraction.

    Args:
        frame_s: frame size in seconds (> 0).
        step: the fraction of the frame the window advances (> 0).
        sample_rate: in Hz.

    Returns:
        ``(L, H)``: frame length and hop in samples.

    >>> frame_geometry(0.34, 0.9, 16000)
    (5440, 4896)
    """
    if not frame_s > 0:
        raise ValueError(f"frame_s must be positive, got {frame_s}")
    if not step > 0:
        raise ValueError(f"step must be positive, got {step}")
    length = int(round(frame_s * sample_rate))
    if length < 2:
        raise ValueError(f"frame of {frame_s} s at {sample_rate} Hz has fewer than 2 samples")
    hop = max(1, int(round(step * length)))
    return length, hop


def num_frames(num_samples: int, frame_length: int, hop: int) -> int:
    """Number of whole frames of ``frame_length`` with ``hop`` in ``num_samples``."""
    if num_samples < frame_length:
        return 0
    return (num_samples - frame_length) // hop + 1


def check_finite(x: Tensor, name: str = "audio") -> None:
    """Raise ``ValueError`` when ``x`` holds a NaN or an infinity."""
    # A sum is finite only when every term is (NaN and infinities propagate): one
    # reduction instead of an element-wise mask, the exact test only when it is not
    # (or the sum overflowed).
    if bool(torch.isfinite(x.sum())):
        return
    if not bool(torch.isfinite(x).all()):
        n_bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} holds {n_bad} NaN or infinite values")


def frame_signal(audio: Tensor, frame_length: int, hop: int) -> Tensor:
    """Cut stereo audio into frames (a strided view, no copy).

    Args:
        audio: ``(..., 2, time)``, channel 0 the left ear.
        frame_length: ``L`` in samples.
        hop: ``H`` in samples.

    Returns:
        ``(..., frames, 2, L)``; ``frames`` may be 0 when the audio is shorter than a frame.

    >>> frame_signal(torch.arange(10.).expand(2, 10), 4, 3).shape
    torch.Size([3, 2, 4])
    """
    if audio.dim() < 2 or audio.size(-2) != 2:
        raise ValueError(f"expected audio shaped (..., 2, time), got {list(audio.shape)}")
    if frame_length < 1 or hop < 1:
        raise ValueError(f"frame_length and hop must be >= 1, got {frame_length}, {hop}")
    check_finite(audio)
    if audio.size(-1) < frame_length:
        shape = list(audio.shape[:-2]) + [0, 2, frame_length]
        return audio.new_zeros(shape)
    return audio.unfold(-1, frame_length, hop).transpose(-3, -2)


def frame_times(n_frames: int, frame_length: int, hop: int, sample_rate: float,
                dtype: torch.dtype = torch.float64) -> Tensor:
    """Centre time in seconds of each frame.

    Returns:
        ``(frames,)``: ``(i * H + L / 2) / fs``.
    """
    starts = torch.arange(n_frames, dtype=torch.float64) * hop
    return ((starts + frame_length / 2.0) / sample_rate).to(dtype)


def history_frames(mono: Tensor, frame_length: int, hop: int, history_length: int) -> Tensor:
    """Windows of ``W = history_length`` samples that end where each frame ends.

    The causal selectors analyse the ``W >= L`` samples up to a frame's last sample, so
    the decision still comes at the frame's end. The signal is zero-padded on the left
    by ``W - L`` (a stream starts from silence), so there is one window per frame.

    Args:
        mono: ``(..., time)``.

    Returns:
        ``(..., frames, W)``.

    >>> history_frames(torch.arange(1., 11.), 4, 3, 6)[0].tolist()
    [0.0, 0.0, 1.0, 2.0, 3.0, 4.0]
    """
    if history_length < frame_length:
        raise ValueError(f"history of {history_length} samples is shorter than the frame "
                         f"({frame_length})")
    padded = torch.nn.functional.pad(mono, (history_length - frame_length, 0))
    if mono.size(-1) < frame_length:
        return mono.new_zeros(list(mono.shape[:-1]) + [0, history_length])
    n = (mono.size(-1) - frame_length) // hop + 1
    return padded.unfold(-1, history_length, hop)[..., :n, :]


@dataclass(frozen=True)
class FrameGeometry:
    """The sizes every per-frame computation shares, validated once.

    ``frame_length`` ``L`` and ``hop`` ``H`` in samples, the lag range ``max_lag`` ``K``
    (``L > K``), and ``history_length`` ``W >= L``, the mono window ending with each
    frame that the causal selectors analyse.
    """

    sample_rate: int
    frame_length: int
    hop: int
    max_lag: int
    history_length: int

    def __post_init__(self):
        if self.frame_length <= self.max_lag:
            raise ValueError(f"frame of {self.frame_length} samples is not longer than the lag "
                             f"range K = {self.max_lag}: use longer frames")
        if self.history_length < self.frame_length:
            raise ValueError(f"history of {self.history_length} samples is shorter than the "
                             f"frame ({self.frame_length})")

    @classmethod
    def of(cls, frame_s: float, step: float, sample_rate: int, max_lag: int,
           history_s: float = 0.5) -> "FrameGeometry":
        """The geometry of frames of ``frame_s`` seconds, hop ``step`` of a frame, and
        a history window of ``history_s`` seconds (at least one frame)."""
        length, hop = frame_geometry(frame_s, step, sample_rate)
        history = max(length, int(round(history_s * sample_rate)))
        return cls(int(sample_rate), length, hop, int(max_lag), history)
