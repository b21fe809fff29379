"""The tracker's options, and the framing and thresholds that feed it, searched on a
dataset, cross-validated.

The frame estimates (azimuth, ratio, confidence) depend on the framing only, so the
pipeline runs once per framing and recording; a candidate's thresholds select its
measurements from the ratios, and its tracker options step over them. The candidates
are a scrambled Sobol sequence over the space (``configs/track_space.toml``), the base
parameters first, so they do not depend on the data: one pool serves every fold, each
fold takes the candidate with the lowest sigma-weighted :func:`track_cost` on its
training recordings, and the held-out recordings are scored with their fold's choice.
The tracker's options are tensors (:func:`~torchdoa.functional.tracking.track_step`),
so a batch of candidates runs over all recordings in one pass.
"""
import math
from dataclasses import dataclass, replace
from typing import Dict, List, Optional, Sequence, Tuple

import torch

from ..functional.tracking import TRACK_OPTIONS, run_tracker
from ..functional.voice import select_frames
from ..io.config import Params
from ..selectors import get_selector

#: The range of each option when the space file gives none: (low, high, scale).
DEFAULT_RANGES: Dict[str, Tuple[float, float, str]] = {
    "walk_deg_s": (2.0, 60.0, "log"),
    "meas_std_deg": (2.0, 20.0, "log"),
    "gate": (1.0, 10.0, "log"),
    "birth_window_s": (0.5, 3.0, "linear"),
    "birth_gate_deg": (5.0, 30.0, "linear"),
    "min_weight": (0.0, 0.8, "linear"),
    "hold_s": (0.5, 8.0, "log"),
    "max_speed_deg_s": (0.0, 60.0, "linear"),
    "speed_tc_s": (0.3, 5.0, "log"),
    "ego_tc_s": (3.0, 100.0, "log"),
    "ego_suppress": (0.0, 1.0, "linear"),
    "memory": (0.0, 0.9, "linear"),
}
DEFAULT_BIRTH_COUNTS = (1, 2, 3, 4)
TRACK_KEYS = ("rmse_deg", "coverage", "false_track_frac", "onset_to_track_s", "front_back_confusion",
              "front_back_after_turn", "front_back_resolved")


@dataclass(frozen=True)
class TrackSpace:
    """Ranges of :data:`~torchdoa.functional.tracking.TRACK_OPTIONS` (an option left out is
    fixed at the base parameters' value), the birth counts to try (empty: the base's
    alone), and optionally the
    framings (``frame_s`` and ``step`` lists, every pair), the ratio selector's
    thresholds (``low`` a range, ``width`` = high / low a range; both or neither) and the
    frame selectors to try (``voice``, registered names: e.g. the confidence gate with
    and without silero-vad's)."""

    ranges: Dict[str, Tuple[float, float, str]]
    birth_counts: Tuple[int, ...] = DEFAULT_BIRTH_COUNTS
    frame_s: Tuple[float, ...] = ()
    step: Tuple[float, ...] = ()
    low: Optional[Tuple[float, float, str]] = None
    width: Optional[Tuple[float, float, str]] = None
    voice: Tuple[str, ...] = ()

    @staticmethod
    def from_dict(d: dict) -> "TrackSpace":
        """From a ``[track]`` table: ``option = [low, high]`` or ``[low, high, "log"]``,
        ``birth_count = [1, 2, 3]``, ``frame_s = [0.2, 0.34]``, ``step = [0.5, 0.9]``,
        ``low = [1.0, 8.0, "log"]``, ``width = [1.5, 30.0, "log"]``,
        ``voice = ["srmr+confidence", "srmr+confidence+silero"]``. A table without
        ``birth_count`` keeps the base's, as it keeps every option it leaves out."""
        ranges = {}
        lists = {}
        for key, value in d.items():
            if key in ("birth_count", "frame_s", "step", "voice"):
                if not (isinstance(value, list) and value):
                    raise ValueError(f"[track] {key} must be a non-empty list, got {value!r}")
                lists[key] = value
                continue
            if key not in TRACK_OPTIONS and key not in ("low", "width"):
                raise ValueError(f"[track] {key}: not a tracker option; they are {TRACK_OPTIONS}, "
                                 "birth_count, frame_s, step, low, width and voice")
            ranges[key] = _range(key, value)
        if ("low" in ranges) != ("width" in ranges):
            raise ValueError("[track] low and width come together (high = low * width)")
        if "width" in ranges and ranges["width"][0] <= 1.0:
            raise ValueError("[track] width must be above 1 (high = low * width)")
        counts = tuple(int(c) for c in lists.get("birth_count", ()))
        if counts and min(counts) < 1:
            raise ValueError(f"[track] birth_count must list positive integers, got {counts!r}")
        frames = tuple(float(f) for f in lists.get("frame_s", ()))
        steps = tuple(float(f) for f in lists.get("step", ()))
        if any(f <= 0 for f in frames) or any(not 0 < f <= 1 for f in steps):
            raise ValueError("[track] frame_s must be positive and step in (0, 1]")
        voices = tuple(str(v) for v in lists.get("voice", ()))
        for v in voices:
            get_selector(v)  # a clear error for an unknown name
        low, width = ranges.pop("low", None), ranges.pop("width", None)
        return TrackSpace(ranges, counts, frames, steps, low, width, voices)


def _range(key: str, value) -> Tuple[float, float, str]:
    if not (isinstance(value, list) and len(value) in (2, 3)):
        raise ValueError(f"[track] {key} must be [low, high] or [low, high, \"log\"], got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    scale = value[2] if len(value) == 3 else "linear"
    if scale not in ("linear", "log") or not lo <= hi or (scale == "log" and lo <= 0):
        raise ValueError(f"[track] {key} = {value!r}: need low <= high (> 0 on a log scale) "
                         "and the scale linear or log")
    return lo, hi, scale


def _draw(r: Tuple[float, float, str], x: float) -> float:
    lo, hi, scale = r
    if scale == "log":
        return math.exp(math.log(lo) + x * (math.log(hi) - math.log(lo)))
    return lo + x * (hi - lo)


def _pick(options: Sequence, x: float):
    return options[min(int(x * len(options)), len(options) - 1)]


#: The space of ``configs/track_space.toml`` (a test keeps the two the same).
DEFAULT_SPACE = TrackSpace(dict(DEFAULT_RANGES), DEFAULT_BIRTH_COUNTS, (0.15, 0.2, 0.34),
                           (0.5, 0.9), (0.5, 8.0, "log"), (1.5, 30.0, "log"))


#: The tracker's options alone (framing and thresholds fixed), as ``compare --track-candidates``
#: searches them per fold on frames that a fold's model and thresholds already selected.
#: Beside the default ranges it draws ``weight_power`` (1-30, log): the frames' confidence
#: scale is the fold's timing's (the learned weighting's peak ratios sit at 1.0-1.1).
TRACKER_SPACE = TrackSpace(dict(DEFAULT_RANGES, weight_power=(1.0, 30.0, "log")), DEFAULT_BIRTH_COUNTS)


def load_track_space(path) -> TrackSpace:
    """The ``[track]`` table of a TOML file."""
    import tomllib

    with open(path, "rb") as f:
        data = tomllib.load(f)
    if "track" not in data:
        raise ValueError(f"{path}: no [track] table")
    return TrackSpace.from_dict(data["track"])


def sample_candidates(space: TrackSpace, n: int, base: Params, seed: int = 0) -> List[Params]:
    """``n`` parameter sets: ``base`` first, then a scrambled Sobol sequence over the
    space's ranges (log-uniform where the scale is log), birth counts, framings,
    thresholds and selectors (a space without ``voice`` draws the same sequence as
    before that dimension existed)."""
    if n < 1:
        raise ValueError(f"need at least one candidate, got {n}")
    for v in (base.voice,) + space.voice:
        if space.low is not None and get_selector(v).probability:
            raise ValueError(f"[track] low and width are a ratio selector's thresholds; "
                             f"{v} decides p > 0.5: leave them out")
    names = sorted(space.ranges)
    engine = torch.quasirandom.SobolEngine(len(names) + 5 + bool(space.voice), scramble=True, seed=seed)
    # SobolEngine.draw(0) raises (torch 2.14), so one candidate, the base alone, draws none
    u = engine.draw(n - 1, dtype=torch.float64).tolist() if n > 1 else []
    out = [base]
    for row in u:
        values = {"track_" + name: _draw(space.ranges[name], row[j]) for j, name in enumerate(names)}
        j = len(names)
        if space.birth_counts:
            values["track_birth_count"] = _pick(space.birth_counts, row[j])
        if space.frame_s:
            values["frame_s"] = _pick(space.frame_s, row[j + 1])
        if space.step:
            values["step"] = _pick(space.step, row[j + 2])
        if space.low is not None and space.width is not None:
            values["low"] = _draw(space.low, row[j + 3])
            values["high"] = values["low"] * _draw(space.width, row[j + 4])
        if space.voice:
            values["voice"] = _pick(space.voice, row[j + 5])
        out.append(replace(base, **values))
    return out


def track_cost(metrics: dict, false_weight: float = 1.0, front_back_weight: float = 0.0) -> float:
    """What the search minimises per recording: the share of speech time without a track
    within 10 deg of the talker (``1 - coverage``) plus ``false_weight`` times the share
    of non-speech time with a false track (two shares of time in the same units; a weight
    above 1 for a robot that must not turn to its own fan), plus ``front_back_weight``
    times the front-back confusion share after the first head turn while it still tells
    the side (``front_back_resolved``, in recordings where the head turns: until the
    talker crosses the interaural axis with the head still, after which a side is a guess
    the search should not be paid for; coverage counts a confused track as a miss
    already, and this term asks for the side a turn told)."""
    cost = (1.0 - metrics["coverage"]) + false_weight * metrics["false_track_frac"]
    fb = metrics["front_back_resolved"]
    if front_back_weight and math.isfinite(fb):
        cost += front_back_weight * fb
    return cost


def _inputs(times, azimuth, confidence, ratio, recs, speech=None):
    """The recordings' frame inputs (per recording ``(frames,)`` times, azimuths,
    confidences and ratios, and the speech detector's say or None) padded to the
    longest, ``(recordings, frames)`` each; padded frames have a NaN ratio, so no
    threshold selects them, and are never scored."""
    from ..core.tracking import measurement_weight, recording_yaw_deg

    n = max(int(t.numel()) for t in times)
    rows = {k: [] for k in ("t", "az", "w", "ratio", "yaw", "speech")}
    speech = [None] * len(times) if speech is None else speech
    for tm, az, conf, rt, rec, sp in zip(times, azimuth, confidence, ratio, recs, speech, strict=True):
        m = int(tm.numel())
        pad = n - m
        step = float(tm[1] - tm[0]) if m > 1 else 1.0
        t = torch.cat([tm.double(), tm[-1].double() + step * torch.arange(1, pad + 1)])
        yaw = torch.deg2rad(recording_yaw_deg(rec, tm))
        zeros = torch.zeros(pad, dtype=torch.float64)
        rows["t"].append(t)
        rows["az"].append(torch.cat([az.double(), zeros]))
        rows["w"].append(torch.cat([measurement_weight(conf), zeros]))
        rows["ratio"].append(torch.cat([rt.double(), zeros + math.nan]))
        rows["yaw"].append(torch.cat([yaw, yaw[-1:].expand(pad) if m else zeros]))
        heard = torch.ones(m, dtype=torch.bool) if sp is None else sp.bool()
        rows["speech"].append(torch.cat([heard, torch.zeros(pad, dtype=torch.bool)]))
    return {k: torch.stack(v) for k, v in rows.items()}


def _track_inputs(tracks, recs):
    """:func:`_inputs` of pipeline tracks (:func:`~torchdoa.core.tracking.track_confidence`)."""
    from ..core.tracking import track_confidence

    return _inputs([tr.times for tr in tracks], [tr.azimuth for tr in tracks],
                   [track_confidence(tr) for tr in tracks], [tr.ratio for tr in tracks], recs,
                   [tr.speech for tr in tracks])


def _groups(candidates: Sequence[Params], batch: int, by_framing: bool = True):
    """The candidates' indices in chunks of ``batch`` that step together: one selector
    and framing (``by_framing``), birth count and number of speeds each."""
    from ..core.tracking import belief_speeds

    groups: Dict[tuple, List[int]] = {}
    for i, p in enumerate(candidates):
        speeds = belief_speeds(p)
        key = ((p.voice, p.frame_s, p.step) if by_framing else ()) + (p.track_birth_count, speeds)
        groups.setdefault(key, []).append(i)
    return [(key, idx[j:j + batch]) for key, idx in sorted(groups.items())
            for j in range(0, len(idx), batch)]


def _step_candidates(candidates: Sequence[Params], idx: List[int], x: Dict, valid, birth: int,
                     speeds: int):
    """The tracker of the candidates ``idx`` over the inputs ``x`` (:func:`_inputs`) and
    ``valid`` ``(candidates or 1, recordings, frames)``: ``(candidates, recordings,
    frames, 6)``."""
    opts = {k: torch.tensor([float(getattr(candidates[i], "track_" + k)) for i in idx],
                            dtype=torch.float64).unsqueeze(-1) for k in TRACK_OPTIONS}
    return run_tracker(x["t"], x["az"], x["w"], valid, x["yaw"], birth_count=birth,
                       speeds=speeds, speech=x["speech"], **opts)


def evaluate_candidates(candidates: Sequence[Params], recs, batch: int = 32,
                        progress: bool = False) -> List[List[dict]]:
    """The track metrics of every candidate on every recording, ``[candidate][recording]``
    dicts of :data:`TRACK_KEYS`. The pipeline runs once per selector and framing;
    candidates of one selector, framing, birth count and number of speeds step together,
    ``batch`` at a time, over all recordings at once, each with its own thresholds'
    selection."""
    from ..core.pipeline import Pipeline
    from ..core.tracking import score_recording_track, track_reference

    out: List[Optional[List[dict]]] = [None] * len(candidates)
    frames: Dict[Tuple[str, float, float], tuple] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(candidates), desc="tracker candidates", unit="set")
    for (voice, frame_s, step, birth, speeds), idx in _groups(candidates, batch):
        if (voice, frame_s, step) not in frames:
            p0 = candidates[idx[0]]
            tracks = Pipeline(p0, recs[0].sample_rate).evaluate(recs).tracks
            refs = [track_reference(tr.times, rec) for tr, rec in zip(tracks, recs, strict=True)]
            # one selector and framing at a time
            frames = {(voice, frame_s, step): (tracks, _track_inputs(tracks, recs), refs)}
        tracks, x, refs = frames[(voice, frame_s, step)]
        valid = select_frames(x["ratio"], torch.tensor([candidates[i].low for i in idx]),
                              torch.tensor([candidates[i].high for i in idx]))  # (C, R, F)
        cols = _step_candidates(candidates, idx, x, valid, birth, speeds)
        for c, i in enumerate(idx):
            out[i] = [score_recording_track(cols[c, r, :n], tr.times, rec, refs[r], valid[c, r, :n],
                                            tr.azimuth)
                      for r, (tr, rec) in enumerate(zip(tracks, recs, strict=True))
                      for n in [tr.times.numel()]]
        if bar is not None:
            bar.update(len(idx))
    if bar is not None:
        bar.close()
    return out  # type: ignore[return-value]


def candidates_on_frames(candidates: Sequence[Params], recs, times: Sequence[torch.Tensor],
                         azimuth: Sequence[torch.Tensor], confidence: Sequence[torch.Tensor],
                         good: Sequence[torch.Tensor], batch: int = 32) -> List[List[dict]]:
    """The track metrics of every candidate's tracker options on frames already
    estimated and selected (per recording ``(frames,)`` times, azimuths in rad, peak
    confidences and good flags; e.g. a fold's network and thresholds), ``[candidate]
    [recording]`` as :func:`evaluate_candidates`; the candidates' thresholds are not
    read, and their framing and selector only for the speech detector's say on the
    frames (:func:`~torchdoa.core.tracking.detected_speech` of the first candidate's,
    which must be the frames' own)."""
    from ..core.tracking import detected_speech, score_recording_track, track_reference

    ratio = [torch.where(g.bool(), 1.0, math.nan).double() for g in good]
    speech = [detected_speech(rec, candidates[0], t.numel()) for rec, t in zip(recs, times, strict=True)]
    x = _inputs(times, azimuth, confidence, ratio, recs, speech)
    valid = (x["ratio"] == 1.0).unsqueeze(0)  # padded frames are NaN: never valid
    refs = [track_reference(t, rec) for t, rec in zip(times, recs, strict=True)]
    out: List[Optional[List[dict]]] = [None] * len(candidates)
    for (birth, speeds), idx in _groups(candidates, batch, by_framing=False):
        cols = _step_candidates(candidates, idx, x, valid, birth, speeds)
        for c, i in enumerate(idx):
            out[i] = [score_recording_track(cols[c, r, :t.numel()], t, rec, refs[r], good[r], azimuth[r])
                      for r, (t, rec) in enumerate(zip(times, recs, strict=True))]
    return out  # type: ignore[return-value]


def weighted_cost(per_recording: List[dict], weights: Sequence[float], which: Sequence[int],
                  false_weight: float = 1.0, front_back_weight: float = 0.0) -> float:
    """The sigma-weighted mean :func:`track_cost` over the recordings ``which``."""
    total = sum(weights[r] for r in which)
    return sum(weights[r] * track_cost(per_recording[r], false_weight, front_back_weight)
               for r in which) / total


@dataclass
class TrackSearch:
    """What :func:`track_search` found: ``best`` (chosen on all recordings, in-sample),
    ``chosen[r]`` (the candidate index of the fold that held recording ``r`` out),
    ``metrics[candidate][recording]``, and the candidates."""

    candidates: List[Params]
    metrics: List[List[dict]]
    best: int
    chosen: Dict[int, int]
    folds: List[List[int]]

    def held_out(self) -> List[dict]:
        """Each held-out recording's metrics under its fold's choice (empty without folds)."""
        return [self.metrics[self.chosen[r]][r] for r in sorted(self.chosen)]

    def in_sample(self) -> List[dict]:
        """Each recording's metrics under the choice made on all of them."""
        return self.metrics[self.best]


def track_search(recs, base: Params, space: TrackSpace = DEFAULT_SPACE, n: int = 256,
                 folds: Optional[List[List[int]]] = None, seed: int = 0, batch: int = 32,
                 progress: bool = False, false_weight: float = 1.0, front_back_weight: float = 0.0,
                 extra: Sequence = ()) -> TrackSearch:
    """Search the tracker's options (and the space's framings and thresholds) on
    ``recs`` around ``base``: the in-sample choice, and with ``folds`` (lists of
    held-out recording indices) each fold's choice on its training recordings, by
    :func:`track_cost` with ``false_weight`` and ``front_back_weight``. ``extra``
    recordings (e.g. simulated scenes with head turns, which teach front and back) are
    in every fold's training and never held out; their metrics follow ``recs``' in
    :attr:`TrackSearch.metrics`."""
    candidates = sample_candidates(space, n, base, seed)
    everything = list(recs) + list(extra)
    metrics = evaluate_candidates(candidates, everything, batch, progress)
    weights = [r.weight for r in everything]
    everyone = list(range(len(everything)))

    def best_on(which):
        costs = [weighted_cost(m, weights, which, false_weight, front_back_weight) for m in metrics]
        return min(range(len(candidates)), key=costs.__getitem__)

    best = best_on(everyone)
    chosen: Dict[int, int] = {}
    for held in folds or []:
        pick = best_on([r for r in everyone if r not in held])
        for r in held:
            chosen[r] = pick
    return TrackSearch(candidates, metrics, best, chosen, folds or [])
