"""The pipeline on a live stream: chunks of audio in, the rows of completed frames out.

:class:`StreamingDOA` keeps its state in buffers: the last ``B`` samples (the only
ones a frame still to come can need: ``B = L``, or the history window ``W`` of the
causal selectors), the last frame's state (the selector's row, for the power onsets,
and a stateful weighting's carried state: :meth:`FrameModel.frame_state`) and three
counters. Each chunk completes the frames whose last sample it holds; their features
come from the :class:`~torchdoa.core.frame_model.FrameModel` the offline pipeline
uses, so the rows equal the offline track's.

With the silero selector the module also holds silero-vad's own TorchScript model,
fed the mono mix in whole 512-sample chunks as they arrive (as offline), and the
recent chunk probabilities; that model keeps its state inside, so this selector is
exported with TorchScript only.

A chunk that completes a frame pays for the frame's timing and selection, so it is the
slowest of the stream (the p99 of the compute per chunk). With ``stream_stages = 2``
the chunk that completes a frame computes its timing (spectra, weighting, peak) and the
next chunk its selection, before that chunk reaches the selectors' stream state: the
same rows, each one chunk later, and :meth:`StreamingDOA.flush` returns the rows still
waiting at the end of a stream.

:meth:`StreamingDOA.step` is the same computation as a pure function of the state,
with shapes that depend on the chunk length only (candidate rows and a validity
mask), which is what ``torch.export`` needs; :class:`ExportedStep` wraps it for
``torch.export`` and :func:`initial_state` gives the state of a new stream.
"""
import json
import warnings
from pathlib import Path
from typing import Dict, Optional, Tuple, Union

import torch
from torch import Tensor, nn

from ..functional.framing import check_finite
from ..functional.head import azimuth_from_itd
from ..functional.voice import select_frames
from ..io.columns import N_COLUMNS, ROW_COLUMNS
from ..io.config import Params
from ..selectors.learned import FrameSelector
from .frame_model import FrameModel


def initial_state(frame_length: int, buffer_length: Optional[int] = None,
                  previous_width: int = 1) -> Tuple[Tensor, Tensor, Tensor]:
    """State of a new stream: ``tail (2, B)`` (``B = buffer_length``, default ``L``),
    ``previous (P,)`` (the last frame's :meth:`FrameModel.frame_state`) float32 zeros and
    ``counters (3,)`` int64 zeros (samples seen, next frame start, frames done)."""
    buffer = frame_length if buffer_length is None else buffer_length
    return (torch.zeros(2, buffer), torch.zeros(previous_width),
            torch.zeros(3, dtype=torch.int64))


class StreamingDOA(nn.Module):
    """Stateful DOA for a live stream of float32 ``(2, n)`` chunks, ``n >= 1``.

    ``forward(chunk)`` returns ``(k, 6)`` rows ``time_s, itd_s, azimuth_rad, ratio,
    good, confidence`` (:data:`~torchdoa.io.columns.ROW_COLUMNS`) for the ``k >= 0``
    frames the chunk completes (``time_s`` is the frame centre from the first sample
    since :meth:`reset`). Memory is bounded: the state
    is ``O(L)`` whatever the stream's length.

    The per-frame work is the :class:`~torchdoa.core.frame_model.FrameModel`'s, the
    offline pipeline's own; this module only keeps the stream's state and says which
    frames a chunk completes. ``selector``: the learned selector's weights for
    ``voice = "learned"`` (the package's, or ``params.selector_model``'s, when None).
    ``params.stream_stages >= 2``: each frame's row comes one call later (module
    docstring); :meth:`flush` gives the last ones.
    """

    def __init__(self, params: Params = Params(), sample_rate: int = 16000,
                 selector: Optional[FrameSelector] = None):
        super().__init__()
        self.model = FrameModel.from_params(params, sample_rate, selector)
        geo = self.model.geometry
        self.sample_rate = int(sample_rate)
        self.frame_length, self.hop = geo.frame_length, geo.hop
        self.max_lag = geo.max_lag
        self.voice = params.voice
        self.head = params.head
        self.ear_distance_m = float(params.ear_distance_m)
        self.c = float(params.c)
        self.low = float(params.low)
        self.high = float(params.high)
        self.uses_history = self.model.needs_history
        self.history_length = geo.history_length if self.uses_history else geo.frame_length
        self.buffer_length = self.history_length
        self.stream_level = self.model.stream_level[0]
        self.n_columns = N_COLUMNS
        self.previous_width = self.model.state_width()
        tail, previous, counters = self.initial_state()
        self.register_buffer("tail", tail)
        self.register_buffer("previous", previous)
        self.register_buffer("counters", counters)
        # stream_stages >= 2: the frames whose timing is done and whose selection waits
        # for the next chunk, with what the selection reads of them.
        self.stages = int(params.stream_stages)
        self.register_buffer("p_frames", torch.zeros(0, 2, self.frame_length), persistent=False)
        self.register_buffer("p_history", torch.zeros(0), persistent=False)
        self.register_buffer("p_starts", torch.zeros(0, dtype=torch.int64), persistent=False)
        self.register_buffer("p_spectra", torch.zeros(0), persistent=False)
        self.register_buffer("p_tau", torch.zeros(0), persistent=False)
        self.register_buffer("p_confidence", torch.zeros(0), persistent=False)
        self.register_buffer("p_carried", torch.zeros(0), persistent=False)
        self.register_buffer("p_has_previous", torch.zeros((), dtype=torch.bool), persistent=False)
        # the selector's speech detector's say on the frames of the rows the last call
        # returned (all true without a detector), for the tracker
        self.register_buffer("row_speech", torch.zeros(0, dtype=torch.bool), persistent=False)

    @torch.jit.export
    def reset(self) -> None:
        """Start a new stream: time 0 is the next chunk's first sample."""
        self.tail.zero_()
        self.previous.zero_()
        self.counters.zero_()
        self._clear_pending()
        for s in self.model.selectors:
            s.reset()

    def initial_state(self) -> Tuple[Tensor, Tensor, Tensor]:
        """The state of a new stream for :meth:`step`."""
        return initial_state(self.frame_length, self.buffer_length, self.previous_width)

    def _history(self, buf: Tensor, offsets: Tensor) -> Tensor:
        """Mono windows of ``W`` samples ending with the frames at ``offsets`` of ``buf``."""
        if not self.uses_history:
            return buf.new_zeros(0)
        w = self.history_length
        index = (offsets + self.frame_length - w).unsqueeze(-1) + torch.arange(w, dtype=torch.int64)
        return 0.5 * (buf[0][index] + buf[1][index])

    def _candidates(self, chunk: Tensor, tail: Tensor,
                    counters: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The next ``kmax = (n - 1) // H + 2`` frames, of which those that end in the
        chunk are valid: ``(kmax, 2, L)`` frames, their ``(kmax, W)`` history windows
        (empty without a causal selector), ``(kmax,)`` starts, ``(kmax,)`` validity, and
        the extended buffer ``(2, B + n)``.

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
        skew = self.buffer_length - length
        offsets = (starts - (seen - self.buffer_length)).clamp(skew, skew + n)
        index = offsets.unsqueeze(-1) + torch.arange(length, dtype=torch.int64)
        frames = buf[:, index].transpose(0, 1)
        return frames, self._history(buf, offsets), starts, valid, buf

    def _rows(self, frames: Tensor, history: Tensor, starts: Tensor, previous: Tensor,
              counters: Tensor) -> Tuple[Tensor, Tensor]:
        """Rows of consecutive frames that follow the frame whose state is ``previous``:
        ``(k, 2, L) -> (k, 6)``, and each frame's state ``(k, P)``."""
        spectra, tau, confidence, carried = self._timings(frames, previous)
        return self._selection(frames, history, starts, previous, counters[2] > 0, spectra, tau,
                               confidence, carried)

    def _timings(self, frames: Tensor, previous: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """The first stage of :meth:`_rows`: ``(k, 2, L)`` frames -> their spectra, ITDs
        ``(k,)``, confidences ``(k,)`` and the weighting's carried states ``(k, R)``."""
        _, states = self.model.split_state(previous)
        spectra, taus, confidences, carried = self.model.timings(frames.contiguous(), states)
        return spectra, taus[0], confidences[0], carried[0]

    def _selection(self, frames: Tensor, history: Tensor, starts: Tensor, previous: Tensor,
                   has_previous: Tensor, spectra: Tensor, tau: Tensor, confidence: Tensor,
                   carried: Tensor) -> Tuple[Tensor, Tensor]:
        """The second stage of :meth:`_rows`: the selection of the frames whose
        :meth:`_timings` are given, their ``(k, 6)`` rows and states ``(k, P)``."""
        previous_rows, _ = self.model.split_state(previous)
        scores = self.model.selector_rows(frames.contiguous(), spectra, history.contiguous(),
                                          [confidence])
        ratio = self.model.ratios(scores, previous_rows, has_previous, starts)[0].to(tau.dtype)
        azimuth = azimuth_from_itd(tau, self.ear_distance_m, self.c, self.head)
        good = select_frames(ratio, self.low, self.high)
        times = (starts.to(torch.float64) + self.frame_length / 2.0) / float(self.sample_rate)
        rows = torch.stack([times.to(tau.dtype), tau, azimuth, ratio, good.to(tau.dtype),
                            confidence], -1)
        return rows, self.model.frame_state(scores, [carried]).to(tau.dtype)

    def _finish_pending(self) -> Tuple[Tensor, Tensor]:
        """The selection of the frames whose timing an earlier chunk computed
        (``stream_stages >= 2``): their ``(k, 6)`` rows, ``(0, 6)`` when none wait, and
        the selector's speech detector's say on them ``(k,)``, read as their selection
        reads the stream."""
        k = self.p_starts.size(0)
        if k == 0:
            return torch.zeros(0, self.n_columns), torch.zeros(0, dtype=torch.bool)
        speech = self.model.speech(self.p_starts)
        rows, scores = self._selection(self.p_frames, self.p_history, self.p_starts, self.previous,
                                       self.p_has_previous, self.p_spectra, self.p_tau,
                                       self.p_confidence, self.p_carried)
        self.previous.copy_(scores[k - 1])
        self._clear_pending()
        return rows, speech

    def _clear_pending(self) -> None:
        self.p_frames = torch.zeros(0, 2, self.frame_length)
        self.p_history = torch.zeros(0)
        self.p_starts = torch.zeros(0, dtype=torch.int64)
        self.p_spectra = torch.zeros(0)
        self.p_tau = torch.zeros(0)
        self.p_confidence = torch.zeros(0)
        self.p_carried = torch.zeros(0)

    @torch.jit.export
    def flush(self) -> Tensor:
        """The rows of the frames still waiting for their selection (``stream_stages >=
        2``: those the last chunk completed), ``(k, 6)``; call it at the end of a stream."""
        rows, speech = self._finish_pending()
        self.row_speech = speech
        return rows

    def _check(self, chunk: Tensor) -> None:
        if chunk.dim() != 2 or chunk.size(0) != 2 or chunk.size(1) < 1:
            raise ValueError(f"expected a chunk shaped (2, n) with n >= 1, got {list(chunk.shape)}")
        if chunk.dtype != torch.float32:
            raise ValueError(f"expected float32 audio, got {chunk.dtype}")
        check_finite(chunk, "chunk")

    def forward(self, chunk: Tensor) -> Tensor:
        """``(2, n) -> (k, 6)`` rows of the frames this chunk completes (with
        ``stream_stages >= 2``, of those the chunk before completed)."""
        self._check(chunk)
        # Before this chunk reaches the selectors' stream state: the waiting frames read
        # what the chunk that completed them left there, as they would have then.
        waiting, waiting_speech = self._finish_pending()
        speech = [waiting_speech]
        if self.stream_level:
            for s in self.model.selectors:
                s.observe(chunk)
        n = chunk.size(-1)
        length = self.frame_length
        seen = int(self.counters[0])
        start = int(self.counters[1])
        buf = torch.cat([self.tail, chunk], -1)
        end = seen + n
        k = (end - length - start) // self.hop + 1 if end >= start + length else 0
        rows = waiting
        if k > 0:
            offset = start - (seen - self.buffer_length)
            span = buf[:, offset: offset + (k - 1) * self.hop + length]
            frames = span.unfold(-1, length, self.hop).transpose(0, 1).contiguous()
            starts = start + torch.arange(k, dtype=torch.int64) * self.hop
            offsets = offset + torch.arange(k, dtype=torch.int64) * self.hop
            history = self._history(buf, offsets)
            if self.stages >= 2:
                spectra, tau, confidence, carried = self._timings(frames, self.previous)
                self.p_frames, self.p_history, self.p_starts = frames, history, starts
                self.p_spectra, self.p_tau, self.p_confidence = spectra, tau, confidence
                self.p_carried = carried
                self.p_has_previous = self.counters[2] > 0
                # The next frame's timing continues from these frames' carried state; the
                # selector rows stay the last selected frame's until the selection runs.
                previous_rows, _ = self.model.split_state(self.previous)
                self.previous.copy_(self.model.frame_state(previous_rows, [carried[k - 1]]))
            else:
                rows, scores = self._rows(frames, history, starts, self.previous, self.counters)
                self.previous.copy_(scores[k - 1])
                speech.append(self.model.speech(starts))
        self.row_speech = torch.cat(speech)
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
            ``rows (kmax, 6)``, ``valid (kmax,)`` bool (the rows to keep, a prefix), and
            the new ``tail``, ``previous``, ``counters``. ``kmax = (n - 1) // H + 2``.
        """
        frames, history, starts, valid, buf = self._candidates(chunk, tail, counters)
        width = self.previous_width

        def compute(frames: Tensor, history: Tensor, starts: Tensor, previous: Tensor,
                    counters: Tensor) -> Tuple[Tensor, Tensor]:
            return self._rows(frames, history, starts, previous, counters)

        def skip(frames: Tensor, history: Tensor, starts: Tensor, previous: Tensor,
                 counters: Tensor) -> Tuple[Tensor, Tensor]:
            return (frames.new_zeros(frames.size(0), self.n_columns),
                    frames.new_zeros(frames.size(0), width))

        # Most chunks of a live stream complete no frame: skip their features.
        rows, scores = torch.cond(valid.any(), compute, skip,
                                  (frames, history, starts, previous, counters))
        k = valid.sum()
        last = (k - 1).clamp(min=0)
        new_previous = torch.where(k > 0, scores[last], previous)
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
    if stream.stream_level:
        raise ValueError(f"the {stream.voice} selector keeps its model's state inside the model: "
                         "export it with --format torchscript")
    if stream.stages > 1:
        # step() is one pure function per chunk; a caller of the program spreads its work.
        raise ValueError(f"stream_stages = {stream.stages} is the TorchScript module's: export "
                         "it with --format torchscript, or with --stream-stages 1 for pt2")
    n = torch.export.Dim("n", min=1, max=1 << 24)
    example = (torch.zeros(2, 3 * stream.hop + 7),) + stream.initial_state()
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
        # each stage delays a frame's row by a chunk; flush() returns the rows still waiting
        "stream_stages": stream.stages,
        "state": {"tail": [2, stream.buffer_length], "previous": [stream.previous_width],
                  "counters": [3]},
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
