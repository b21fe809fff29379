"""The talker tracker on top of the frame estimates: offline over a whole track, and as a
stateful module for the stream (TorchScript). Both run
:func:`torchdoa.functional.tracking.track_step` frame by frame, so they agree exactly."""
import math
from typing import Dict, List, Optional, Tuple

import torch
from torch import Tensor, nn

from ..functional.metrics import (
    first_turn_s,
    frame_rows,
    same_place_since,
    still_axis_crossing_s,
    talker_azimuth_at,
    turn_separation_deg,
)
from ..functional.tracking import TRACK_COLUMNS, TRACK_OPTIONS, bin_centres, initial_state, track_step
from ..io.columns import AZIMUTH, CONFIDENCE, GOOD, TIME
from ..io.config import Params

__all__ = ["TalkerTracker", "ExportedTrackStep", "track_columns", "measurement_weight", "tracker_options",
           "track_confidence_and_yaw", "track_confidence", "detected_speech", "recording_yaw_deg",
           "track_reference",
           "score_recording_track",
           "save_tracker_program", "save_tracking_stream", "TRACK_COLUMNS", "STATE_NAMES"]


def measurement_weight(confidence: Tensor) -> Tensor:
    """A frame's weight in the tracker from its confidence (peak over the strongest
    rival, >= 1): ``1 - 1 / confidence``, 0 for two equal peaks, towards 1 for one."""
    return (1.0 - 1.0 / confidence.clamp(min=1.0)).to(torch.float64)


class TalkerTracker(nn.Module):
    """One talker's track, a frame at a time: ``forward(time_s, head_az, weight, valid,
    yaw, state, speech=None) -> (out, state)``, inputs ``(...)`` (s, rad, [0, 1], bool,
    rad; ``speech`` bool, the selector's speech detector's say, None for none),
    ``out`` ``(..., 6)`` in :data:`TRACK_COLUMNS` order. The options are ``params``' ``track_*``."""

    def __init__(self, params: Params = Params(), bins: int = 360):
        super().__init__()
        self.bins = bins
        self.birth_count = int(params.track_birth_count)
        self.speeds = belief_speeds(params)
        self.register_buffer("grid", bin_centres(bins), persistent=False)
        # the options as 0-dim tensors, as the functional takes them (batched in the search)
        opts = tracker_options(params)
        self.register_buffer("options", torch.stack([opts[k] for k in TRACK_OPTIONS]), persistent=False)

    @torch.jit.export
    def initial_state(self) -> List[Tensor]:
        return initial_state([], self.bins, self.birth_count, self.speeds)

    def forward(self, time_s: Tensor, head_az: Tensor, weight: Tensor, valid: Tensor, yaw: Tensor,
                state: List[Tensor], speech: Optional[Tensor] = None) -> Tuple[Tensor, List[Tensor]]:
        o = self.options
        state, out = track_step(state, time_s, head_az, weight, valid, yaw, self.grid,
                                o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7], o[8], o[9], o[10], o[11],
                                o[12], o[13], o[14], o[15], o[16], o[17], o[18], o[19], o[20], o[21], o[22],
                                o[23], o[24], speech=speech)
        return out, state


def belief_speeds(params: Params) -> int:
    """The rows of the tracker's belief for ``params``: ``track_speeds`` with the
    constant-velocity model (``track_max_speed_deg_s`` > 0); else 2 with a still mode
    (``track_still_walk_deg_s`` > 0: a moving row and a still one, both of speed 0); else 1,
    a random walk alone, which needs no other row."""
    if params.track_max_speed_deg_s > 0:
        return int(params.track_speeds)
    return 2 if params.track_still_walk_deg_s > 0 else 1


def tracker_options(params: Params) -> Dict[str, Tensor]:
    """``params``' ``track_*`` values of :data:`TRACK_OPTIONS`, as 0-dim float64 tensors."""
    return {k: torch.tensor(float(getattr(params, "track_" + k)), dtype=torch.float64)
            for k in TRACK_OPTIONS}


def track_columns(times: Tensor, azimuth: Tensor, good: Tensor, confidence: Tensor,
                  params: Params = Params(), yaw_deg: Optional[Tensor] = None,
                  speech: Optional[Tensor] = None) -> Tensor:
    """The tracker over one recording's frames (``(frames,)`` each: s, rad, bool, peak
    ratio; the head's yaw in degrees at the frame times, 0 when not given; the
    selector's speech detector's say, bool, None without one):
    ``(frames, 6)`` float64 in :data:`TRACK_COLUMNS` order."""
    tracker = TalkerTracker(params)
    yaw = torch.zeros_like(times, dtype=torch.float64) if yaw_deg is None else torch.deg2rad(yaw_deg.double())
    weight = measurement_weight(confidence)
    state = tracker.initial_state()
    rows = []
    for i in range(times.numel()):
        out, state = tracker(times[i].double(), azimuth[i].double(), weight[i], good[i].bool(),
                             yaw[i], state, None if speech is None else speech[i].bool())
        rows.append(out)
    if not rows:
        return torch.zeros(0, len(TRACK_COLUMNS), dtype=torch.float64)
    return torch.stack(rows)


def track_confidence_and_yaw(track, rec) -> Tuple[Tensor, Tensor]:
    """What the tracker reads of a pipeline :class:`~torchdoa.core.pipeline.Track` beside
    its times, azimuths and good flags: each frame's confidence (100, one clear peak,
    where the track has none) and the head's yaw in degrees at the frame times (from
    ``rec``'s ``REC.yaw.csv``, 0 without one), each ``(frames,)``."""
    return track_confidence(track), recording_yaw_deg(rec, track.times)


def detected_speech(rec, params: Params, frames: int) -> Optional[Tensor]:
    """The speech detector's say on the first ``frames`` frames of ``rec``'s audio under
    ``params``' selector and framing, as the pipeline's track holds it (``Track.speech``),
    ``(frames,)`` bool; None where the selector has no detector."""
    from ..selectors import get_selector

    if not get_selector(params.voice).detects_speech:
        return None
    from .frame_model import FrameModel

    # the detector alone: the timing is not read
    model = FrameModel.from_params(params.replace(timing="phat"), rec.sample_rate)
    return model.offline_speech(rec.audio.to(torch.float32))[:frames]


def track_confidence(track) -> Tensor:
    """A pipeline track's ``(frames,)`` confidences, 100 (one clear peak) where it has none."""
    return track.confidence if track.confidence is not None else torch.full_like(track.times, 100.0)


def recording_yaw_deg(rec, times: Tensor) -> Tensor:
    """The head's yaw in degrees at ``times`` ``(frames,)``, from ``rec``'s
    ``REC.yaw.csv`` (0 without one): ``(frames,)`` float64."""
    yaw = getattr(rec, "yaw", None) if rec is not None else None
    return yaw.at(times).double() if yaw is not None else torch.zeros_like(times, dtype=torch.float64)


def recording_track(track, rec, params: Params = Params(), yaw_deg: Optional[Tensor] = None) -> Tensor:
    """The tracker over a pipeline :class:`~torchdoa.core.pipeline.Track` of a
    recording, with the recording's yaw track (``REC.yaw.csv``) unless ``yaw_deg``
    ``(frames,)`` is given: ``(frames, 6)``."""
    conf, rec_yaw = track_confidence_and_yaw(track, rec)
    return track_columns(track.times, track.azimuth, track.good, conf, params,
                         rec_yaw if yaw_deg is None else yaw_deg, track.speech)


def track_reference(times: Tensor, rec) -> dict:
    """``rec``'s labels at frame ``times`` ``(frames,)`` as
    :func:`~torchdoa.functional.metrics.track_metrics` reads them (``speech``, ``truth``,
    ``row``, ``row_start_s``, ``row_end_az`` and, where the head turns, ``yaw`` and
    ``row_end_yaw``, ``after_turn``, the frames a head turn of 30 degrees has told front
    from back, and ``resolved``, those of them before the talker crosses the interaural
    axis with the head still), and ``turn_separation_deg``, how far apart that turn put
    the readings of the talker and of its mirror hypothesis
    (:func:`~torchdoa.functional.metrics.turn_separation_deg`, the talker where the
    labels put them at the turn's end; NaN without such a turn): the same for every
    tracker run over those frames."""
    lab = rec.labels
    speech, truth = lab.frames(times)
    ref = {"speech": speech, "truth": truth,
           "row": frame_rows(times, lab.start_s),
           "row_start_s": lab.start_s, "row_end_az": torch.deg2rad(lab.azimuth_end_deg),
           "yaw": None, "row_end_yaw": None, "after_turn": None, "resolved": None,
           "turn_separation_deg": math.nan}
    if getattr(rec, "yaw", None) is not None:
        ref["yaw"] = torch.deg2rad(rec.yaw.at(times.double()).double())
        start_yaw = rec.yaw.at(lab.start_s).double()
        end_yaw = rec.yaw.at(lab.end_s).double()
        ref["row_end_yaw"] = torch.deg2rad(end_yaw)
        began, turned = first_turn_s(rec.yaw.time_s, rec.yaw.yaw_deg)
        ref["after_turn"] = same_place_since(times, lab.start_s, lab.azimuth_start_deg + start_yaw,
                                             lab.azimuth_end_deg + end_yaw, turned)
        crossed = still_axis_crossing_s(lab.start_s, lab.end_s, lab.azimuth_start_deg,
                                        lab.azimuth_end_deg, start_yaw, end_yaw, turned)
        ref["resolved"] = ref["after_turn"] & (times.double() < crossed)
        if math.isfinite(turned):
            yaw_end, yaw_begin = rec.yaw.at(torch.tensor([turned, began], dtype=torch.float64)).tolist()
            talker = talker_azimuth_at(turned, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                                       lab.azimuth_end_deg, start_yaw, end_yaw, yaw_end)
            ref["turn_separation_deg"] = float(turn_separation_deg(torch.tensor(talker),
                                                                   torch.tensor(yaw_end - yaw_begin)))
    return ref


def score_recording_track(columns: Tensor, times: Tensor, rec, reference: Optional[dict] = None,
                          good: Optional[Tensor] = None, azimuth: Optional[Tensor] = None) -> dict:
    """:func:`~torchdoa.functional.metrics.track_metrics` of tracker ``columns``
    ``(frames, 6)`` at ``times`` against ``rec``'s labels (``reference``: their
    :func:`track_reference`, when already at hand); ``good`` and ``azimuth`` ``(frames,)``,
    the tracker's measurements (selected frames and their azimuths in rad), give
    ``uncovered_before_measurement``."""
    from ..functional.metrics import track_metrics

    r = track_reference(times, rec) if reference is None else reference
    m = track_metrics(times, columns[:, 0], columns[:, 4] > 0, r["speech"], r["truth"], r["row"],
                      r["row_start_s"], r["row_end_az"], yaw=r["yaw"], row_end_yaw=r["row_end_yaw"],
                      after_turn=r["after_turn"], measured=good, measured_azimuth=azimuth,
                      resolved=r.get("resolved"), asked=columns[:, 5] != 0)
    m["turn_separation_deg"] = r.get("turn_separation_deg", math.nan)
    return m


def weighted_track_metrics(per_recording: List[dict], weights: List[float]) -> dict:
    """The sigma-weighted mean of each track metric over the recordings where it is
    finite (NaN where it is finite in none)."""
    import math

    out = {}
    for key in per_recording[0] if per_recording else []:
        pairs = [(m[key], w) for m, w in zip(per_recording, weights, strict=True) if math.isfinite(m[key])]
        total = sum(w for _, w in pairs)
        out[key] = sum(v * w for v, w in pairs) / total if total else math.nan
    return out


class TrackingDOA(nn.Module):
    """The streaming DOA with the talker tracker after it: ``forward(chunk, yaw)`` returns
    the stream's ``(k, 6)`` rows (:class:`~torchdoa.core.streaming.StreamingDOA`, unchanged)
    and, in a second output, the ``(k, 6)`` track rows of the same frames
    (:data:`TRACK_COLUMNS`), ``yaw`` the head's yaw in rad (a 0-dim tensor) while the
    chunk was recorded. The tracker's state lives in buffers beside the stream's.

    ``params.stream_stages``: 2, the stream's selection one call after the chunk that
    completes a frame (the rows and track rows come one call later); 3, the tracker one
    call after that too (two calls later), so no chunk pays for a frame's timing,
    selection and tracker at once. The tracker reads the yaw of the chunk that completed
    the frame whatever the stages, so the outputs are the same; :meth:`flush` gives those
    still waiting at the end of a stream."""

    def __init__(self, params: Params = Params(), sample_rate: int = 16000):
        super().__init__()
        from .streaming import StreamingDOA

        self.stream = StreamingDOA(params, sample_rate)
        self.tracker = TalkerTracker(params)
        # the row columns as attributes: TorchScript reads no module-level ints
        self.i_time, self.i_azimuth, self.i_good, self.i_confidence = TIME, AZIMUTH, GOOD, CONFIDENCE
        self.n_track_columns = len(TRACK_COLUMNS)
        state = self.tracker.initial_state()
        self.register_buffer("t_belief", state[0])
        self.register_buffer("t_active", state[1])
        self.register_buffer("t_id", state[2])
        self.register_buffer("t_last", state[3])
        self.register_buffer("t_now", state[4])
        self.register_buffer("t_head", state[5])
        self.register_buffer("t_yaw", state[6])
        self.register_buffer("t_cand", state[7])
        self.register_buffer("t_ego", state[8])
        self.register_buffer("t_born", state[9])
        self.register_buffer("t_heard", state[10])
        self.register_buffer("t_side_talker", state[11])
        self.register_buffer("t_side_heads", state[12])
        # stream_stages 3: the stream's rows of the last call, tracked in the next, and the
        # yaw of the chunk that completed them; the yaw of the last call.
        self.register_buffer("p_rows", torch.zeros(0, self.stream.n_columns), persistent=False)
        self.register_buffer("p_speech", torch.zeros(0, dtype=torch.bool), persistent=False)
        self.register_buffer("p_yaw", torch.zeros((), dtype=torch.float64), persistent=False)
        self.register_buffer("last_yaw", torch.zeros((), dtype=torch.float64), persistent=False)

    def _state(self) -> List[Tensor]:
        return [self.t_belief, self.t_active, self.t_id, self.t_last, self.t_now, self.t_head,
                self.t_yaw, self.t_cand, self.t_ego, self.t_born, self.t_heard, self.t_side_talker,
                self.t_side_heads]

    def _keep(self, state: List[Tensor]) -> None:
        bufs = self._state()
        for j in range(len(bufs)):
            bufs[j].copy_(state[j])

    @torch.jit.export
    def reset(self) -> None:
        self.stream.reset()
        self._keep(self.tracker.initial_state())
        self.p_rows = torch.zeros(0, self.stream.n_columns)
        self.p_speech = torch.zeros(0, dtype=torch.bool)
        self.p_yaw.zero_()
        self.last_yaw.zero_()

    def _track(self, rows: Tensor, yaw: Tensor, speech: Tensor) -> Tensor:
        """The tracker over ``(k, 6)`` stream rows, ``yaw`` the head's while the chunk
        that completed them was recorded, ``speech`` ``(k,)`` the selector's speech
        detector's say on them: ``(k, 6)`` track rows."""
        state = self._state()
        out: List[Tensor] = []
        for i in range(rows.size(0)):
            r = rows[i].to(torch.float64)
            o, state = self.tracker(r[self.i_time], r[self.i_azimuth],
                                    measurement_weight(r[self.i_confidence]), r[self.i_good] > 0, yaw, state,
                                    speech[i])
            out.append(o)
        self._keep(state)
        if len(out) == 0:
            return torch.zeros(0, self.n_track_columns, dtype=torch.float64)
        return torch.stack(out)

    def forward(self, chunk: Tensor, yaw: Tensor) -> Tuple[Tensor, Tensor]:
        y = yaw.to(torch.float64)
        rows = self.stream(chunk)
        speech = self.stream.row_speech
        # With stream_stages >= 2 the stream's rows are of the frames the chunk before
        # completed, and the tracker reads the head's yaw of that chunk.
        row_yaw = self.last_yaw.clone() if self.stream.stages >= 2 else y
        self.last_yaw.copy_(y)
        if self.stream.stages >= 3:
            # The rows of the call before get their track now, these the next call.
            done, done_yaw, done_speech = self.p_rows, self.p_yaw.clone(), self.p_speech
            self.p_rows = rows
            self.p_speech = speech
            self.p_yaw.copy_(row_yaw)
            return done, self._track(done, done_yaw, done_speech)
        return rows, self._track(rows, row_yaw, speech)

    @torch.jit.export
    def flush(self) -> Tuple[Tensor, Tensor]:
        """The rows and track rows still waiting (``stream_stages >= 2``); call it at the
        end of a stream."""
        done, done_yaw, done_speech = self.p_rows, self.p_yaw.clone(), self.p_speech
        self.p_rows = torch.zeros(0, self.stream.n_columns)
        self.p_speech = torch.zeros(0, dtype=torch.bool)
        first = self._track(done, done_yaw, done_speech)
        rows = self.stream.flush()
        last = self._track(rows, self.last_yaw, self.stream.row_speech)
        return torch.cat([done, rows]), torch.cat([first, last])


def save_tracking_stream(params: Params, path, sample_rate: int = 16000):
    """Write :class:`TrackingDOA` as TorchScript with the stream's metadata
    (``torchdoa.json``) plus its ``track_columns`` and inputs."""
    import json
    import warnings
    from pathlib import Path

    from .streaming import METADATA_FILE, script, stream_metadata

    module = TrackingDOA(params, sample_rate)
    meta = stream_metadata(module.stream, params)
    meta.update({"format": "torchdoa-track-stream/1", "track_columns": list(TRACK_COLUMNS),
                 "inputs": {"chunk": "(2, n) float32", "yaw": "() float64, rad, + = turned left"}})
    path = Path(path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated")
        torch.jit.save(script(module), str(path), _extra_files={METADATA_FILE: json.dumps(meta)})
    return path


#: The tracker's state, in the order of :func:`~torchdoa.functional.tracking.initial_state`.
STATE_NAMES = ["belief", "active", "track_id", "last_s", "now_s", "cand_head", "cand_yaw", "cand_s", "ego",
               "born_s", "heard_s", "side_talker", "side_heads"]


class ExportedTrackStep(nn.Module):
    """One frame of :class:`TalkerTracker` with its state as separate tensors (in
    :data:`STATE_NAMES` order), the module ``torch.export`` traces: ``forward(time_s,
    head_az, weight, valid, yaw, *state) -> (out (6,), *state)``."""

    def __init__(self, tracker: TalkerTracker):
        super().__init__()
        self.tracker = tracker

    def forward(self, time_s: Tensor, head_az: Tensor, weight: Tensor, valid: Tensor, yaw: Tensor,
                belief: Tensor, active: Tensor, track_id: Tensor, last_s: Tensor, now_s: Tensor,
                cand_head: Tensor, cand_yaw: Tensor, cand_s: Tensor, ego: Tensor,
                born_s: Tensor, heard_s: Tensor, side_talker: Tensor,
                side_heads: Tensor) -> Tuple[Tensor, ...]:
        out, state = self.tracker(time_s, head_az, weight, valid, yaw,
                                  [belief, active, track_id, last_s, now_s, cand_head, cand_yaw, cand_s, ego,
                                   born_s, heard_s, side_talker, side_heads])
        return (out,) + tuple(state)


def save_tracker_program(params: Params, path):
    """Write the tracker's per-frame step as a ``torch.export`` program
    (``torch.export.load(path).module()``) with ``torchdoa.json``: the inputs, the state's
    names, shapes and initial values' rule, and the track columns. It follows the pt2
    stream of ``torchdoa export --format pt2``: feed it each valid row's time, azimuth,
    ``1 - 1 / confidence`` and good flag. The pt2 stream has no speech detector (silero-vad
    is TorchScript-only), so the program takes no speech say: with ``track_support_s``
    every rejected frame the track expects may hold it."""
    import json
    from pathlib import Path

    from .streaming import METADATA_FILE

    tracker = TalkerTracker(params)
    state = tracker.initial_state()
    f64 = torch.float64
    example = (torch.zeros((), dtype=f64), torch.zeros((), dtype=f64), torch.zeros((), dtype=f64),
               torch.zeros((), dtype=torch.bool), torch.zeros((), dtype=f64)) + tuple(state)
    program = torch.export.export(ExportedTrackStep(tracker), example)
    meta = {"format": "torchdoa-track-step/1", "params": params.to_dict(),
            "track_columns": list(TRACK_COLUMNS),
            "inputs": {"time_s": "() float64", "head_az": "() float64, rad, the row's azimuth",
                       "weight": "() float64, 1 - 1 / confidence", "valid": "() bool, the row's good",
                       "yaw": "() float64, rad, + = turned left"},
            "state": {name: {"shape": list(t.shape), "dtype": str(t.dtype).replace("torch.", "")}
                      for name, t in zip(STATE_NAMES, state, strict=True)},
            "initial_state": {"belief": "1 / belief.numel() everywhere", "last_s": -1e9,
                              "cand_s": -1e9, "heard_s": -1e9, "others": 0}}
    path = Path(path)
    torch.export.save(program, str(path), extra_files={METADATA_FILE: json.dumps(meta)})
    return path
