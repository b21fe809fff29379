"""The pipeline on a live stream: chunks of audio in, the rows of completed frames out.

:class:`StreamingDOA` keeps its state in buffers: the last ``L`` samples (the only
ones a frame still to come can need), the previous frame (for the power onsets) and
three counters. Each chunk completes the frames whose last sample it holds; their
features come from :func:`torchdoa.features.block_features`, the same function the
offline pipeline uses, so the rows equal the offline track's.

:meth:`StreamingDOA.step` is the same computation as a pure function of the state,
with shapes that depend on the chunk length only (candidate rows and a validity
mask), which is what ``torch.export`` needs; :class:`ExportedStep` wraps it for
``torch.export`` and :func:`initial_state` gives the state of a new stream.
"""
import json
import warnings
from pathlib import Path
from typing import Dict, List, Tuple, Union

import torch
from torch import Tensor, nn

from .config import Params
from .features import block_features, feature_kernels
from .framing import check_finite, frame_geometry
from .head import azimuth_from_itd
from .itd import max_lag
from .voice import frame_power, onset_ratio, power_onset_literal_ratio, select_frames

ROW_COLUMNS = ("time_s", "itd_s", "azimuth_rad", "ratio", "good")


def initial_state(frame_length: int) -> Tuple[Tensor, Tensor, Tensor]:
    """State of a new stream: ``tail (2, L)``, ``previous (2, L)`` float32 zeros and
    ``counters (3,)`` int64 zeros (samples seen, next frame start, frames done)."""
    return (torch.zeros(2, frame_length), torch.zeros(2, frame_length),
            torch.zeros(3, dtype=torch.int64))


class StreamingDOA(nn.Module):
    """Stateful DOA for a live stream of float32 ``(2, n)`` chunks, ``n >= 1``.

    ``forward(chunk)`` returns ``(k, 5)`` rows ``time_s, itd_s, azimuth_rad, ratio,
    good`` for the ``k >= 0`` frames the chunk completes (``time_s`` is the frame
    centre from the first sample since :meth:`reset`). Memory is bounded: the state
    is ``O(L)`` whatever the stream's length.
    """

    def __init__(self, params: Params = Params(), sample_rate: int = 16000):
        super().__init__()
        self.sample_rate = int(sample_rate)
        self.frame_length, self.hop = frame_geometry(params.frame_s, params.step, sample_rate)
        self.max_lag = max_lag(params.ear_distance_m, sample_rate, params.c)
        if self.frame_length <= self.max_lag:
            raise ValueError(f"frame of {self.frame_length} samples is not longer than the lag "
                             f"range K = {self.max_lag}")
        self.timings: List[str] = [params.timing]
        self.voices: List[str] = [params.voice]
        self.voice = params.voice
        self.head = params.head
        self.ear_distance_m = float(params.ear_distance_m)
        self.c = float(params.c)
        self.low = float(params.low)
        self.high = float(params.high)
        self.scot_width = int(params.scot_width)
        basis, kernels = feature_kernels(self.frame_length, sample_rate, self.max_lag)
        self.register_buffer("basis", basis, persistent=False)
        self.register_buffer("srmr_kernels", kernels, persistent=False)
        tail, previous, counters = initial_state(self.frame_length)
        self.register_buffer("tail", tail)
        self.register_buffer("previous", previous)
        self.register_buffer("counters", counters)

    @torch.jit.export
    def reset(self) -> None:
        """Start a new stream: time 0 is the next chunk's first sample."""
        self.tail.zero_()
        self.previous.zero_()
        self.counters.zero_()

    def _candidates(self, chunk: Tensor, tail: Tensor,
                    counters: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """The next ``kmax = (n - 1) // H + 2`` frames, of which those that end in the
        chunk are valid: ``(kmax, 2, L)`` frames, ``(kmax,)`` starts, ``(kmax,)``
        validity, and the extended buffer ``(2, L + n)``.

        At most ``kmax - 1`` frames end in a chunk; the spare candidate keeps the frame
        count above 1, which ``torch.export`` cannot otherwise trace for every ``n``.
        """
        n = chunk.size(-1)
        length = self.frame_length
        buf = torch.cat([tail, chunk], -1)
        seen = counters[0]
        # Frame ends lie in (seen, seen + n] and are hop apart.
        kmax = (n - 1) // self.hop + 2
        starts = counters[1] + torch.arange(kmax, dtype=torch.int64) * self.hop
        valid = starts + length <= seen + n
        offsets = (starts - (seen - length)).clamp(0, n)
        index = offsets.unsqueeze(-1) + torch.arange(length, dtype=torch.int64)
        frames = buf[:, index].transpose(0, 1)
        return frames, starts, valid, buf

    def _rows(self, frames: Tensor, starts: Tensor, previous: Tensor,
              counters: Tensor) -> Tensor:
        """Rows of consecutive frames that follow ``previous``; ``(k, 2, L) -> (k, 5)``."""
        frames = frames.contiguous()
        tau, score = block_features(frames, float(self.sample_rate), self.max_lag, self.timings,
                                    self.voices, self.basis, self.srmr_kernels, self.scot_width)
        tau = tau[0]
        first = counters[2] == 0
        if self.voice == "po":
            ratio = onset_ratio(torch.cat([frame_power(previous).unsqueeze(0), score[0]]))[1:]
        elif self.voice == "po_literal":
            ratio = power_onset_literal_ratio(torch.cat([previous.unsqueeze(0), frames]))[1:]
        else:
            ratio = score[0]
        if self.voice != "srmr":
            # The stream's first frame has no previous frame: r_0 = 1 as offline.
            is_first = (torch.arange(ratio.size(0)) == 0) & first
            ratio = torch.where(is_first, torch.ones_like(ratio), ratio)
        azimuth = azimuth_from_itd(tau, self.ear_distance_m, self.c, self.head)
        good = select_frames(ratio, self.low, self.high)
        times = (starts.to(torch.float64) + self.frame_length / 2.0) / float(self.sample_rate)
        return torch.stack([times.to(tau.dtype), tau, azimuth, ratio, good.to(tau.dtype)], -1)

    def _check(self, chunk: Tensor) -> None:
        if chunk.dim() != 2 or chunk.size(0) != 2 or chunk.size(1) < 1:
            raise ValueError(f"expected a chunk shaped (2, n) with n >= 1, got {list(chunk.shape)}")
        if chunk.dtype != torch.float32:
            raise ValueError(f"expected float32 audio, got {chunk.dtype}")
        check_finite(chunk, "chunk")

    def forward(self, chunk: Tensor) -> Tensor:
        """``(2, n) -> (k, 5)`` rows of the frames this chunk completes."""
        self._check(chunk)
        n = chunk.size(-1)
        length = self.frame_length
        seen = int(self.counters[0])
        start = int(self.counters[1])
        buf = torch.cat([self.tail, chunk], -1)
        end = seen + n
        k = (end - length - start) // self.hop + 1 if end >= start + length else 0
        if k > 0:
            offset = start - (seen - length)
            span = buf[:, offset: offset + (k - 1) * self.hop + length]
            frames = span.unfold(-1, length, self.hop).transpose(0, 1)
            starts = start + torch.arange(k, dtype=torch.int64) * self.hop
            rows = self._rows(frames, starts, self.previous, self.counters)
            self.previous.copy_(frames[k - 1])
        else:
            rows = torch.zeros(0, 5)
        self.tail.copy_(buf[:, n:])
        self.counters[0] += n
        self.counters[1] += k * self.hop
        self.counters[2] += k
        return rows

    def step(self, chunk: Tensor, tail: Tensor, previous: Tensor,
             counters: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """:meth:`forward` as a pure function of the state, with static shapes.

        Args:
            chunk: ``(2, n)`` float32.
            tail, previous, counters: the state, from :func:`initial_state` for a new
                stream or from the previous call.

        Returns:
            ``rows (kmax, 5)``, ``valid (kmax,)`` bool (the rows to keep, a prefix), and
            the new ``tail``, ``previous``, ``counters``. ``kmax = (n - 1) // H + 2``.
        """
        frames, starts, valid, buf = self._candidates(chunk, tail, counters)

        def compute(frames: Tensor, starts: Tensor, previous: Tensor,
                    counters: Tensor) -> Tensor:
            return self._rows(frames, starts, previous, counters)

        def skip(frames: Tensor, starts: Tensor, previous: Tensor,
                 counters: Tensor) -> Tensor:
            return frames.new_zeros(frames.size(0), 5)

        # Most chunks of a live stream complete no frame: skip their features.
        rows = torch.cond(valid.any(), compute, skip, (frames, starts, previous, counters))
        k = valid.sum()
        last = (k - 1).clamp(min=0)
        new_previous = torch.where(k > 0, frames[last], previous)
        n = chunk.size(-1)
        new_counters = counters + torch.stack([torch.full_like(k, n), k * self.hop, k])
        return rows, valid, buf[:, n:], new_previous, new_counters


class ExportedStep(nn.Module):
    """:meth:`StreamingDOA.step` as ``forward``, the module ``torch.export`` traces."""

    def __init__(self, stream: StreamingDOA):
        super().__init__()
        self.stream = stream

    def forward(self, chunk: Tensor, tail: Tensor, previous: Tensor,
                counters: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        return self.stream.step(chunk, tail, previous, counters)


def script(stream: StreamingDOA) -> torch.jit.ScriptModule:
    """The TorchScript module of a stream (``torch.jit.script``)."""
    with warnings.catch_warnings():
        # Deprecated upstream but what the robot PC loads; export_program is the successor.
        warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated")
        return torch.jit.script(stream)


def export_program(stream: StreamingDOA) -> "torch.export.ExportedProgram":
    """The stream's :meth:`~StreamingDOA.step` through ``torch.export``, the chunk
    length dynamic (``1 <= n``)."""
    length = stream.frame_length
    n = torch.export.Dim("n", min=1, max=1 << 24)
    example = (torch.zeros(2, 3 * stream.hop + 7),) + initial_state(length)
    # Size-oblivious reasoning keeps one candidate frame (n <= H) inside the range.
    with torch.fx.experimental._config.patch(backed_size_oblivious=True):
        return torch.export.export(ExportedStep(stream), example,
                                   dynamic_shapes=({1: n}, None, None, None))


def stream_metadata(stream: StreamingDOA, params: Params) -> Dict:
    """What a plain-torch consumer needs to know: rate, frame, columns, state shapes."""
    length = stream.frame_length
    return {
        "format": "torchdoa-stream/1",
        "sample_rate": stream.sample_rate,
        "frame_length": length,
        "hop": stream.hop,
        "params": params.to_dict(),
        "columns": list(ROW_COLUMNS),
        "state": {"tail": [2, length], "previous": [2, length], "counters": [3]},
    }


METADATA_FILE = "torchdoa.json"


def save_stream(params: Params, path: Union[str, Path], sample_rate: int = 16000,
                format: str = "torchscript") -> Path:
    """Write the streaming module as TorchScript (``torch.jit.load``) or as a
    ``torch.export`` program (``torch.export.load``, :meth:`StreamingDOA.step`'s
    signature), with :func:`stream_metadata` as the extra file ``torchdoa.json``."""
    stream = StreamingDOA(params, sample_rate)
    meta = json.dumps(stream_metadata(stream, params))
    path = Path(path)
    if format not in ("torchscript", "pt2"):
        raise ValueError(f"unknown export format '{format}': expected torchscript or pt2")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated")
        # The fixed matrices are constants of the program, which the packager notes.
        warnings.filterwarnings("ignore", message="No complete tensor found")
        if format == "torchscript":
            torch.jit.save(script(stream), str(path), _extra_files={METADATA_FILE: meta})
        else:
            torch.export.save(export_program(stream), str(path),
                              extra_files={METADATA_FILE: meta})
    return path
