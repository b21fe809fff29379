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
from typing import Dict, Tuple

import torch
from torch import Tensor

from ..functional.framing import num_frames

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
    with _LOCK, torch.no_grad():
        model = load_vad()
        model.reset_states()
        for i in range(0, x.numel() - n + 1, n):
            probs.append(model(x[i:i + n], sample_rate).reshape(1))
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
