"""silero-vad as a frame selector: the strong off-the-shelf speech detector.

The model (PyPI ``silero-vad``, which ships it as TorchScript) gives a speech
probability for every 512-sample chunk of 16 kHz mono audio (256 at 8 kHz), run in
order so that its recurrent state sees the whole past. A frame's ratio is the mean
probability of the chunks that lie inside it, known at the frame's end like every
other ratio; the selection is ``low < p < high`` as for the paper's ratios.
"""
import threading
import warnings
import weakref
from typing import Dict, List, Tuple

import torch
from torch import Tensor

from ..functional.framing import FrameGeometry, num_frames
from .base import Selector

_MODEL = None
# The model keeps its recurrent state inside: one caller at a time (the grid's threads).
_LOCK = threading.RLock()
# Probabilities of a recording depend on its audio only: computed once per tensor
# (keyed by identity; tensors compare elementwise, so no WeakKeyDictionary).
_CACHE: Dict[int, Tuple["weakref.ref[Tensor]", Tensor]] = {}


def chunk_length(sample_rate: int) -> int:
    if sample_rate == 16000:
        return 512
    if sample_rate == 8000:
        return 256
    raise ValueError(f"silero-vad runs at 16000 or 8000 Hz, not {sample_rate} Hz: resample "
                     f"the dataset (--resample 16000)")


def load_vad():
    """The packaged silero-vad TorchScript model (``pip install silero-vad``), shared by
    the offline computations (under a lock)."""
    global _MODEL
    if _MODEL is None:
        _MODEL = new_vad()
    return _MODEL


def new_vad():
    """A fresh silero-vad model, with a state of its own (for a streaming module)."""
    threads = torch.get_num_threads()
    try:
        from silero_vad import load_silero_vad
    except ImportError as exc:
        raise ValueError("the silero selector needs the silero-vad package: "
                         "pip install 'torchdoa[vad]'") from exc
    finally:
        # Importing silero_vad sets torch's global thread count to 1.
        torch.set_num_threads(threads)
    with warnings.catch_warnings():
        # silero-vad's own use of deprecated importlib and torch.jit.load calls
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        return load_silero_vad()


def vad_probabilities(mono: Tensor, sample_rate: int) -> Tensor:
    """Speech probability of each whole chunk, ``(time,) -> (time // chunk,)``."""
    if mono.dim() != 1:
        raise ValueError(f"expected mono audio shaped (time,), got {list(mono.shape)}")
    n = chunk_length(sample_rate)
    x = mono.detach().to(torch.float32).contiguous()
    probs = [x.new_zeros(0)]
    threads = torch.get_num_threads()
    with _LOCK, torch.no_grad():
        model = load_vad()
        model.reset_states()
        # A chunk's ops are tiny: intra-op threads only add overhead (4x slower on two
        # busy cores than on one).
        torch.set_num_threads(1)
        try:
            for i in range(0, x.numel() - n + 1, n):
                probs.append(model(x[i:i + n], sample_rate).reshape(1))
        finally:
            torch.set_num_threads(threads)
        model.reset_states()
    return torch.cat(probs)


def frame_speech_probability(chunk_probs: Tensor, chunk: int, frame_length: int, hop: int,
                             n_frames: int) -> Tensor:
    """Mean probability of the chunks inside each frame.

    Frame ``i`` covers ``[i H, i H + L)``; chunk ``j`` covers ``[j n, (j + 1) n)``.
    A frame shorter than two chunks may hold none: it takes the last chunk that ends
    inside it (0 before the first chunk ends).

    Args:
        chunk_probs: ``(chunks,)``.

    Returns:
        ``(frames,)`` float64.
    """
    starts = torch.arange(n_frames, dtype=torch.int64) * hop
    return speech_probability_at(chunk_probs, 0, chunk, frame_length, starts)


def speech_probability_at(chunk_probs: Tensor, first_chunk: int, chunk: int, frame_length: int,
                          starts: Tensor) -> Tensor:
    """:func:`frame_speech_probability` of frames starting at ``starts`` (``(frames,)``
    samples), from the probabilities of chunks ``first_chunk, first_chunk + 1, ...``
    (the streaming module keeps only the recent ones). ``(frames,)`` float64."""
    m = chunk_probs.numel()
    p = chunk_probs.to(torch.float64)
    if m == 0:
        return torch.zeros(starts.shape, dtype=torch.float64)
    stop = (torch.div(starts + frame_length, chunk, rounding_mode="floor")
            - first_chunk).clamp(0, m)
    first = torch.minimum(torch.div(starts + chunk - 1, chunk, rounding_mode="floor")
                          - first_chunk, stop).clamp(min=0)
    count = stop - first
    csum = torch.cat([p.new_zeros(1), torch.cumsum(p, 0)])
    inside = (csum[stop] - csum[first]) / count.clamp(min=1)
    fallback = torch.where(stop > 0, p[(stop - 1).clamp(min=0)], torch.zeros_like(inside))
    return torch.where(count > 0, inside, fallback)


def silero_ratio(audio: Tensor, sample_rate: int, frame_length: int, hop: int) -> Tensor:
    """The silero selector's ratio of each frame of ``(2, time)`` audio, ``(frames,)``.

    The chunk probabilities are cached per audio tensor, so a search pays for the
    model once per recording.
    """
    if audio.dim() != 2 or audio.size(0) != 2:
        raise ValueError(f"expected audio shaped (2, time), got {list(audio.shape)}")
    with _LOCK:
        hit = _CACHE.get(id(audio))
        if hit is not None and hit[0]() is audio:
            probs = hit[1]
        else:
            probs = vad_probabilities(0.5 * (audio[0] + audio[1]), sample_rate)
            key = id(audio)
            _CACHE[key] = (weakref.ref(audio, lambda _: _CACHE.pop(key, None)), probs)
    n = num_frames(audio.size(-1), frame_length, hop)
    return frame_speech_probability(probs, chunk_length(sample_rate), frame_length, hop, n)


class SileroSelector(Selector):
    """``silero``: silero-vad's speech probability of the frame (module docstring).

    Offline, :meth:`offline_ratio` runs the model over the whole recording. In a
    stream, :meth:`observe` feeds it the mono mix in whole chunks as they arrive (as
    offline) and keeps the recent chunk probabilities, from which :meth:`ratio` takes
    each completed frame's; the model keeps its recurrent state inside, so this
    selector is exported with TorchScript only.
    """

    name = "silero"
    probability = True
    stream_level = True
    detects_speech = True

    def __init__(self, geometry: FrameGeometry):
        super().__init__(geometry)
        self.chunk = chunk_length(geometry.sample_rate)  # a clear error for other rates
        self.n_recent = geometry.frame_length // self.chunk + 3
        self.vad = new_vad()
        # samples not yet in a whole chunk, the recent chunk probabilities, and two
        # counts: pending samples, chunks done
        self.register_buffer("pending", torch.zeros(self.chunk))
        self.register_buffer("recent", torch.zeros(self.n_recent))
        self.register_buffer("counts", torch.zeros(2, dtype=torch.int64))
        self.register_buffer("probs", torch.zeros(0))
        self.first_chunk = 0

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        # The ratio comes from the stream (observe), not from a frame's row.
        return frames.new_zeros(frames.shape[:-2] + (1,))

    def offline_ratio(self, audio: Tensor, hop: int, rows: Tensor) -> Tensor:
        return silero_ratio(audio, self.sample_rate, self.frame_length, hop)

    @torch.jit.export
    def reset(self) -> None:
        self.pending.zero_()
        self.recent.zero_()
        self.counts.zero_()
        self.vad.reset_states()

    @torch.jit.export
    def observe(self, chunk: Tensor) -> None:
        mono = 0.5 * (chunk[0] + chunk[1])
        n_pending = int(self.counts[0])
        buf = torch.cat([self.pending[:n_pending], mono])
        size = self.chunk
        n_new = buf.size(0) // size
        probs: List[Tensor] = [self.recent]
        with torch.no_grad():
            for i in range(n_new):
                probs.append(self.vad(buf[i * size:(i + 1) * size], self.sample_rate).reshape(1))
        recent = torch.cat(probs)
        done = int(self.counts[1])
        rest = buf[n_new * size:]
        self.pending[: rest.size(0)] = rest
        self.counts[0] = rest.size(0)
        self.counts[1] = done + n_new
        self.recent.copy_(recent[recent.size(0) - self.n_recent:])
        # the probabilities the frames completed by this chunk read
        self.probs = recent
        self.first_chunk = done - self.n_recent

    def ratio(self, scores: Tensor, previous: Tensor, has_previous: Tensor,
              starts: Tensor) -> Tensor:
        return speech_probability_at(self.probs, self.first_chunk, self.chunk,
                                     self.frame_length, starts)

    def speech(self, starts: Tensor) -> Tensor:
        # silero's own decision, as the ratio's p > 0.5 (the ratio reads the stream alone)
        return self.ratio(torch.zeros(0), torch.zeros(0), torch.zeros((), dtype=torch.bool), starts) > 0.5

    def offline_speech(self, audio: Tensor, hop: int, frames: int) -> Tensor:
        return self.offline_ratio(audio, hop, torch.zeros(0))[:frames] > 0.5
