"""Frame selectors side by side at short frames, under leave-one-recording-out
cross-validation.

For every selector and frame size, each recording in turn is held out: the thresholds
``low < r < high`` (and, for the learned selector, the model) are fitted on the other
recordings and the held-out recording is scored with them. The probability selectors
(silero-vad and the learned selector) decide ``p > 0.5`` as they are meant to be used;
with ``fit_probability_thresholds`` their thresholds are fitted too, the learned
selector's on predictions of models that did not see the recording they predict
(nested leave-one-out), so no held-out label reaches the fit. The paper's own
configuration, untouched, is the reference row. The table reports the
held-out F1 and MSE weighted by sigma (as the objectives of METHOD.md), the mean
absolute error and the onset-to-DOA latency of the paper's Fig. 18: a frame's DOA is
available at the end of the 10 ms chunk that holds its last sample (the streaming
module's compute per chunk, a twentieth of a millisecond, is left out).
"""
import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ..core.pipeline import Pipeline
from ..core.tracking import weighted_track_metrics
from ..functional.framing import frame_geometry
from ..functional.metrics import (
    frame_counts,
    kept_turn_errors,
    objectives_from_counts,
    paired_turn_bootstrap,
)
from ..functional.tracking import TRACK_OPTIONS
from ..functional.voice import OPEN_HIGH
from ..io.columns import AZIMUTH, GOOD, ROW_COLUMNS, TIME
from ..io.config import Params
from ..io.dataset import Recording
from ..selectors import get_selector
from ..selectors.confidence import OWN_TIMING
from ..selectors.gated import ConfidenceGated, SileroGated
from ..tuning.selector_training import recording_selector_frames, selector_dataset, train_selector
from ..tuning.thresholds import fit_gated_without, fit_without, gated, track_frames
from ..tuning.track import (
    TRACKER_SPACE,
    TrackSearch,
    TrackSpace,
    candidates_on_frames,
    sample_candidates,
    track_search,
    weighted_cost,
)
from ..weightings import get_weighting
from .latency import CHUNK_S, StreamRun, onset_latencies

# The selectors compared by default (any registered selector may be named); those
# whose ratio is a probability decide ``p > 0.5`` unless fitted.
SELECTORS = ("srmr", "po", "srmr_causal", "silero", "learned")
DECISION = (0.5, 2.0)
COMPARE_FRAMES = (0.1, 0.15, 0.2, 0.34)


@dataclass
class CompareRow:
    selector: str
    frame_s: float
    f1: float
    mse: float
    mae_deg: float
    latency_mean_s: float
    latency_median_s: float
    n_onsets: int
    n_detected: int

    def markdown(self) -> str:
        return (f"| {self.selector} | {self.frame_s:.2f} | {self.f1:.3f} | {self.mse:.4f} | "
                f"{self.mae_deg:.2f} | {self.latency_mean_s:.3f} | {self.latency_median_s:.3f} | "
                f"{self.n_detected}/{self.n_onsets} |")


COMPARE_HEADER = ("| selector | frame (s) | F1 | MSE (rad^2) | MAE (deg) | latency mean (s) | "
                  "latency median (s) | onsets detected |\n|---|---|---|---|---|---|---|---|")


def _availability(times: np.ndarray, frame_length: int, sample_rate: int,
                  chunk_s: float) -> np.ndarray:
    n = max(1, int(round(chunk_s * sample_rate)))
    end = np.rint(times * sample_rate + frame_length / 2.0)
    return np.ceil(end / n) * n / sample_rate


def compare_selectors(recordings: Sequence[Recording], params: Params = Params(),
                      selectors: Sequence[str] = SELECTORS,
                      frames: Sequence[float] = COMPARE_FRAMES, objective: str = "joint",
                      lam: float = 0.5, tolerance_deg: float = 20.0, chunk_s: float = CHUNK_S,
                      selector_epochs: int = 200, selector_tolerance_deg: float = 5.0,
                      fit_probability_thresholds: bool = False,
                      reference: Union[bool, Params] = True, fit_min_confidence: bool = False,
                      min_recall: float = 0.0,
                      progress: Optional[Callable[[str], None]] = None) -> List[CompareRow]:
    """One :class:`CompareRow` per selector and frame size (see the module docstring),
    after a ``paper`` row: the paper's Table 5 parameters (``Params()`` with the ear
    distance, speed of sound and head of ``params``) or the ``reference`` given, as they
    are, with nothing fitted.

    ``params`` gives the timing method, step, ear distance and history window.
    ``fit_min_confidence``: a confidence-gated selector's ``min_confidence`` is fitted
    per fold with its thresholds (:func:`~torchdoa.tuning.thresholds.fit_gated_thresholds`);
    ``min_recall``: the fits' floor on the training recordings' sigma-weighted recall.
    """
    for sel in selectors:
        get_selector(sel)  # a clear error for an unknown name
        if fit_min_confidence:
            check_gate_fit(sel)
    if len(recordings) < 2:
        raise ValueError("leave-one-recording-out needs at least 2 recordings")
    fs = recordings[0].sample_rate
    n_rec = len(recordings)
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    # models[(i, j)] is trained without recordings i and j (models[(i, i)] without i only):
    # the thresholds of fold i are fitted on predictions for recordings the model never saw.
    models = {}
    nested = fit_probability_thresholds
    # Every selector with a model (learned, learned+confidence) gets the fold's model,
    # never the packaged one, which was trained on recordings that may be held out here.
    if any(get_selector(s).needs_model for s in selectors):
        data = selector_dataset(recordings, params, frames, selector_tolerance_deg)
        for i in range(n_rec):
            for j in range(i, n_rec) if nested else [i]:
                keep = (data.recording != i) & (data.recording != j)
                models[(i, j)] = models[(j, i)] = train_selector(
                    data.features[keep], data.targets[keep], epochs=selector_epochs, sample_rate=fs)
            if progress is not None:
                progress(f"learned selector: models of fold {i + 1}/{n_rec} trained")
    rows = []
    if reference is not False:
        ref = reference if isinstance(reference, Params) else Params(
            ear_distance_m=params.ear_distance_m, c=params.c, head=params.head)
        pipe = Pipeline(ref, fs)
        tracks = [pipe.estimate(rec.audio) for rec in recordings]
        frames_of = [track_frames(t, rec) for t, rec in zip(tracks, recordings, strict=True)]
        rows.append(score_decisions("paper", ref.frame_s, pipe.frame_length, recordings,
                                    frames_of, [t.good for t in tracks], weights, lam,
                                    tolerance_deg, chunk_s))
    for frame_s in frames:
        p = params.replace(frame_s=frame_s)
        length, _ = frame_geometry(frame_s, p.step, fs)
        base = [recording_selector_frames(rec, p) for rec in recordings]
        speech = [b["speech"] for b in base]
        sq_err = [b["error"].square() for b in base]
        for sel in selectors:
            if fit_min_confidence:
                ratios, gates = gate_inputs(p.replace(voice=sel), recordings)
                goods = [fold_decision(sel, i, ratios, speech, sq_err, weights, frame_s, objective,
                                       lam, gates=gates, min_recall=min_recall)[0]
                         for i in range(n_rec)]
            else:
                fold_ratios = _fold_ratios(sel, p, recordings, base, models, nested)
                goods = held_out_goods(sel, fold_ratios, speech, sq_err, weights, frame_s,
                                       objective, lam, fit_probability_thresholds, min_recall)
            rows.append(score_decisions(sel, frame_s, length, recordings, base, goods, weights,
                                        lam, tolerance_deg, chunk_s))
            if progress is not None:
                progress(f"{sel} at {frame_s:.2f} s: F1 {rows[-1].f1:.3f}, MSE {rows[-1].mse:.4f}")
    return rows


def held_out_goods(sel: str, fold_ratios: List[List[torch.Tensor]], speech, sq_err,
                   weights: torch.Tensor, frame_s: float, objective: str, lam: float,
                   fit_probability_thresholds: bool = False,
                   min_recall: float = 0.0) -> List[torch.Tensor]:
    """Each recording's good flags under its fold's thresholds: fitted on the other
    recordings' ``fold_ratios[i]`` (``[fold][recording]``), or ``p > 0.5`` for a
    probability selector unless ``fit_probability_thresholds``."""
    return [fold_goods(sel, i, ratios, speech, sq_err, weights, frame_s, objective, lam,
                       fit_probability_thresholds, min_recall)
            for i, ratios in enumerate(fold_ratios)]


def fold_goods(sel: str, i: int, ratios: List[torch.Tensor], speech, sq_err,
               weights: torch.Tensor, frame_s: float, objective: str, lam: float,
               fit_probability_thresholds: bool = False, min_recall: float = 0.0) -> torch.Tensor:
    """Recording ``i``'s good flags under thresholds fitted on the other recordings'
    ``ratios``, ``speech`` and ``sq_err`` (each per recording), or ``p > 0.5`` for a
    probability selector unless ``fit_probability_thresholds``."""
    low, high = fold_thresholds(sel, i, ratios, speech, sq_err, weights, frame_s, objective, lam,
                                fit_probability_thresholds, min_recall)
    return (ratios[i] > low) & (ratios[i] < high)


def fold_thresholds(sel: str, i: int, ratios: List[torch.Tensor], speech, sq_err,
                    weights: torch.Tensor, frame_s: float, objective: str, lam: float,
                    fit_probability_thresholds: bool = False,
                    min_recall: float = 0.0) -> Tuple[float, float]:
    """Fold ``i``'s (low, high): fitted on the other recordings, or ``p > 0.5`` for a
    probability selector unless ``fit_probability_thresholds``."""
    if get_selector(sel).probability and not fit_probability_thresholds:
        return DECISION
    return fit_without(i, ratios, speech, sq_err, weights, frame_s, objective, lam, min_recall)


def fold_decision(sel: str, i: int, ratios: List[torch.Tensor], speech, sq_err,
                  weights: torch.Tensor, frame_s: float, objective: str, lam: float,
                  gates: Optional[List[torch.Tensor]] = None,
                  min_recall: float = 0.0) -> Tuple[torch.Tensor, float]:
    """Recording ``i``'s good flags and its fold's gate: with ``gates`` (each
    recording's gate confidence, ``ratios`` then the selector's at the gate's floor)
    the gate's ``min_confidence`` is fitted with the thresholds on the other
    recordings; without, :func:`fold_goods` and ``nan``."""
    goods, c = fold_decisions(sel, i, ratios, speech, sq_err, weights, frame_s, objective, lam,
                              gates, min_recall)
    return goods[i], c


def fold_decisions(sel: str, i: int, ratios: List[torch.Tensor], speech, sq_err,
                   weights: torch.Tensor, frame_s: float, objective: str, lam: float,
                   gates: Optional[List[torch.Tensor]] = None,
                   min_recall: float = 0.0) -> Tuple[List[torch.Tensor], float]:
    """As :func:`fold_decision`, the good flags of every recording under fold ``i``'s
    rule (fitted without recording ``i``): the training recordings' selection that a
    search nested in the fold sees."""
    rule = fold_rule(sel, i, ratios, speech, sq_err, weights, frame_s, objective, lam, gates,
                     min_recall)
    return apply_rule(rule, ratios, gates), rule[2]


def fold_rule(sel: str, i: int, ratios: List[torch.Tensor], speech, sq_err,
              weights: torch.Tensor, frame_s: float, objective: str, lam: float,
              gates: Optional[List[torch.Tensor]] = None,
              min_recall: float = 0.0) -> Tuple[float, float, float]:
    """Fold ``i``'s ``(low, high, min_confidence)``, fitted on the recordings but ``i``
    (:func:`fold_decision`'s rule); ``min_confidence`` is ``nan`` without ``gates``."""
    if gates is None:
        low, high = fold_thresholds(sel, i, ratios, speech, sq_err, weights, frame_s, objective,
                                    lam, min_recall=min_recall)
        return low, high, math.nan
    return fit_gated_without(i, ratios, gates, speech, sq_err, weights, frame_s, objective, lam,
                             min_recall)


def apply_rule(rule: Tuple[float, float, float], ratios: List[torch.Tensor],
               gates: Optional[List[torch.Tensor]] = None) -> List[torch.Tensor]:
    """The good flags ``(frames,)`` of recordings with ``ratios`` (and the gate's
    confidences ``gates``, read where the rule has one) under a :func:`fold_rule`: a
    fold's selection applied to recordings it was not fitted on, e.g. training scenes
    of a nested search."""
    low, high, c = rule
    if gates is not None:
        ratios = [gated(r, g, c) for r, g in zip(ratios, gates, strict=True)]
    return [(r > low) & (r < high) for r in ratios]


def has_confidence_gate(sel: str) -> bool:
    """Whether the selector ``sel`` is gated by the confidence (silero's gate around
    it included)."""
    cls = get_selector(sel)
    while issubclass(cls, SileroGated):
        cls = cls.inner_class
    return issubclass(cls, ConfidenceGated)


def check_gate_fit(sel: str, timings: Sequence[str] = ()) -> None:
    """A clear error unless the gate of ``sel`` can be fitted per fold (with each of
    ``timings``)."""
    for t in timings:
        if "min_confidence" in get_weighting(t).options:
            raise ValueError(f"the timing {t!r} reads min_confidence itself (PHAT where PHAT is "
                             "sure), so fitting the gate's would move its switch too")
    if not has_confidence_gate(sel):
        raise ValueError(f"fitting min_confidence needs a confidence-gated selector "
                         f"(srmr+confidence, srmr+confidence+silero), not {sel!r}")
    if get_selector(sel).needs_model:
        raise ValueError(f"fitting min_confidence of {sel!r} would need its model trained "
                         "per fold as well: gate a selector without a model")


def reads_timing_confidence(p: Params) -> bool:
    """Whether ``p``'s selector reads the timing method's own confidence."""
    return p.confidence_timing == OWN_TIMING and (has_confidence_gate(p.voice)
                                                   or p.voice == "confidence")


def gate_inputs(p: Params, recordings: Sequence[Recording],
                weighting: Optional[torch.nn.Module] = None
                ) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
    """Each recording's ratio of ``p``'s gated selector with the gate at its floor
    (``min_confidence`` 1) and its gate's confidence (the ``confidence`` selector's
    ratio, of the same ``confidence_timing``), ``(frames,)`` each, with the timing's
    model ``weighting`` where it takes one: what :func:`fold_decision` fits from (a
    gated ratio at ``c >= 1`` is the floor's where the gate exceeds ``c``). An own gate
    is the track's ``confidence``, so one run of the timing gives both."""
    fs = recordings[0].sample_rate
    floor = Pipeline(p.replace(min_confidence=1.0), fs, weighting=weighting)
    with torch.no_grad():
        if p.confidence_timing == OWN_TIMING:
            tracks = [floor.estimate(r.audio) for r in recordings]
            return [t.ratio.double() for t in tracks], [t.confidence.double() for t in tracks]
        gate = Pipeline(p.replace(voice="confidence"), fs, weighting=weighting)
        return ([floor.features(r.audio)[1].double() for r in recordings],
                [gate.features(r.audio)[1].double() for r in recordings])


def _fold_ratios(sel: str, p: Params, recordings: Sequence[Recording], base: List[Dict],
                 models: Dict, nested: bool) -> List[List[torch.Tensor]]:
    """``[fold][recording]`` ratios of ``sel``: the fold's own model's for a selector with
    a model (gated by the confidence for ``learned+confidence``), else one shared set."""
    n_rec = len(recordings)
    fs = recordings[0].sample_rate
    if not get_selector(sel).needs_model:
        pipe = Pipeline(p.replace(voice=sel), fs)
        return [[pipe.features(rec.audio)[1].double() for rec in recordings]] * n_rec
    with torch.no_grad():
        out = [[models[(i, j if nested else i)](b["features"]).double()
                for j, b in enumerate(base)] for i in range(n_rec)]
    if issubclass(get_selector(sel), ConfidenceGated):
        gate = Pipeline(p.replace(voice="confidence"), fs)
        conf = [gate.features(rec.audio)[1].double() for rec in recordings]
        out = [[torch.where(conf[j] > p.min_confidence, r, torch.zeros_like(r))
                for j, r in enumerate(rows)] for rows in out]
    return out


def decision_objectives(frames_of: Sequence[Dict[str, torch.Tensor]], goods: Sequence[torch.Tensor],
                        weights: torch.Tensor, frame_s: float, lam: float = 0.5
                        ) -> Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]]:
    """The counts (:func:`~torchdoa.functional.metrics.frame_counts`, each
    ``(recordings,)``) and the objectives of recordings' good flags ``goods`` over their
    frames (speech flags and azimuth error, ``(frames,)`` each): what a held-out
    selection scores, the fitted ``objective`` among them."""
    counts = [frame_counts(g, fr["speech"], fr["error"]) for fr, g in zip(frames_of, goods, strict=True)]
    total = {k: torch.stack([c[k] for c in counts]) for k in counts[0]}
    return total, objectives_from_counts(total["n_good"], total["n_speech"], total["tp"], total["sse"],
                                         weights, frame_s, lam)


def score_decisions(name: str, frame_s: float, frame_length: int,
                    recordings: Sequence[Recording], frames_of: Sequence[Dict[str, torch.Tensor]],
                    goods: Sequence[torch.Tensor], weights: torch.Tensor, lam: float,
                    tolerance_deg: float, chunk_s: float) -> CompareRow:
    """A :class:`CompareRow` from each recording's good flags and its frames (speech
    flags, azimuth error, times and azimuths, each ``(frames,)``)."""
    fs = recordings[0].sample_rate
    latencies = []
    for rec, fr, good in zip(recordings, frames_of, goods, strict=True):
        t = fr["times"].double().numpy()
        rows = np.zeros((t.size, len(ROW_COLUMNS)))
        rows[:, TIME], rows[:, AZIMUTH], rows[:, GOOD] = t, fr["azimuth"].double().numpy(), \
            good.double().numpy()
        run = StreamRun(rows, _availability(t, frame_length, fs, chunk_s), np.zeros(0))
        latencies.append(onset_latencies(run, rec.labels, frame_s, tolerance_deg))
    total, obj = decision_objectives(frames_of, goods, weights, frame_s, lam)
    sae, tp = float(total["sae"].sum()), float(total["tp"].sum())
    lat = np.concatenate(latencies)
    found = lat[~np.isnan(lat)]
    return CompareRow(name, frame_s, float((weights * obj["f1"]).sum() / weights.sum()),
                      float(obj["doa"]), math.degrees(sae / tp) if tp else math.inf,
                      float(found.mean()) if found.size else math.nan,
                      float(np.median(found)) if found.size else math.nan,
                      int(lat.size), int(found.size))


def rows_to_json(rows: Sequence[CompareRow]) -> List[Dict]:
    out = []
    for r in rows:
        d = asdict(r)
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = str(v)
        out.append(d)
    return out


@dataclass
class WeightingRow:
    """One timing method at one frame size, held out (:func:`compare_weightings`)."""

    weighting: str
    frame_s: float
    f1: float
    mse: float
    mae_deg: float
    latency_mean_s: float
    n_onsets: int
    n_detected: int
    mae_by_recording: Dict[str, float]  # held-out good speech frames of each recording
    compute_median_ms: float  # TorchScript, per 10 ms chunk, one thread
    compute_p99_ms: float
    # each recording's fold's fitted min_confidence (fit_min_confidence; else empty)
    min_confidence_by_recording: Dict[str, float] = field(default_factory=dict)
    # track=True: the talker tracker over each held-out recording's frames and its
    # fold's decisions (core/tracking.py's metrics), and their sigma-weighted means
    track_by_recording: Dict[str, dict] = field(default_factory=dict)
    track: Dict[str, float] = field(default_factory=dict)
    # track_candidates > 1: the tracker options each recording's fold chose
    track_options_by_recording: Dict[str, dict] = field(default_factory=dict)
    # mae_baseline: each recording's MAE minus the baseline weighting's at the same frame
    # size, and its 95 % interval (paired bootstrap over talker turns), deg: [diff, low, high]
    mae_difference_by_recording: Dict[str, List[float]] = field(default_factory=dict)
    # the fitted objective (compare's --objective) of the held-out selections together
    held_out_objective: float = math.nan
    # choices: the option chosen per fold, the value each recording's fold chose, the fold's
    # inner held-out objective of every value (keyed "%g"), and every value's outer held-out
    # objective with the one it picks (what --write-config deploys)
    chosen_option: str = ""
    chosen_by_recording: Dict[str, float] = field(default_factory=dict)
    choice_scores_by_recording: Dict[str, Dict[str, float]] = field(default_factory=dict)
    choice_scores: Dict[str, float] = field(default_factory=dict)
    choice_deployed: float = math.nan

    def markdown(self, focus: Sequence[str]) -> str:
        each = " | ".join(f"{self.mae_by_recording.get(r, math.nan):.2f}" for r in focus)
        return (f"| {self.weighting} | {self.frame_s:.2f} | {self.f1:.3f} | {self.mse:.4f} | "
                f"{self.mae_deg:.2f} | {each} | {self.latency_mean_s:.3f} | "
                f"{self.n_detected}/{self.n_onsets} | {self.compute_median_ms:.3f} / "
                f"{self.compute_p99_ms:.3f} |")


def weightings_header(focus: Sequence[str]) -> str:
    cols = "".join(f" MAE {r} (deg) |" for r in focus)
    return ("| weighting | frame (s) | F1 | MSE (rad^2) | MAE (deg) |" + cols +
            " latency mean (s) | onsets detected | compute median / p99 (ms/chunk) |\n" +
            "|---" * (8 + len(focus)) + "|")


def compare_weightings(recordings: Sequence[Recording], params: Params, weightings: Sequence[str],
                       frames: Sequence[float] = (0.34,), objective: str = "joint",
                       lam: float = 0.5, tolerance_deg: float = 20.0, chunk_s: float = CHUNK_S,
                       weighting_steps: int = 400, weighting_extra: Sequence[Recording] = (),
                       progress: Optional[Callable[[str], None]] = None,
                       fit_min_confidence: bool = False, floor_in_training: bool = False,
                       min_recall: float = 0.0, track: bool = False,
                       track_candidates: int = 0, track_seed: int = 0,
                       false_weight: float = 1.0,
                       track_space: TrackSpace = TRACKER_SPACE,
                       track_extra: Sequence[Recording] = (),
                       front_back_weight: float = 0.0,
                       mae_baseline: Optional[str] = "phat",
                       phat_regret: float = 0.0,
                       choices: Optional[Tuple[str, Sequence[float]]] = None) -> List[WeightingRow]:
    """Timing methods side by side with ``params``' selector, leave-one-recording-out:
    the selector's thresholds fitted on the other recordings for each held-out one (a
    probability selector decides ``p > 0.5``), F1, MSE and MAE as in
    :func:`compare_selectors`, each recording's own held-out MAE, the onset latency, and
    the TorchScript module's compute per ``chunk_s`` chunk (one thread, the first
    recording streamed).

    A timing method with a model (``learned_phat``) is trained per fold on the other
    recordings alone (:func:`~torchdoa.tuning.weighting_training.fit_weighting`,
    ``weighting_steps`` steps, at the compared frame size), never the packaged model, with
    the ``weighting_extra`` recordings added to every fold's training (never scored), under
    ``params.band_floor`` while it trains where ``floor_in_training`` (otherwise the floor
    comes at inference only); the fold's thresholds are fitted on that model's errors of its
    training recordings (and a selector that reads the timing's own confidence,
    ``confidence_timing = "own"``, reads that model's). ``fit_min_confidence`` and
    ``min_recall`` as in :func:`compare_selectors`: a confidence gate fitted per fold, a
    recall floor on the fits. ``track``: the talker tracker (``params``' options) runs over
    each held-out recording's frames, with its fold's model and decisions, and is scored as
    ``evaluate --track`` scores it; with ``track_candidates`` N > 1 its options are searched
    per fold (:func:`nested_tracker_search`: N candidates of ``track_space``, default
    :data:`~torchdoa.tuning.track.TRACKER_SPACE`, ``params``' first, drawn with
    ``track_seed``), chosen on the fold's training recordings under the fold's model and
    thresholds by the track cost with ``false_weight`` (and ``front_back_weight``), with
    the ``track_extra`` recordings (e.g. simulated scenes with head turns) in every fold's
    training: their frames under the fold's model, selected by its rule, never scored.
    ``mae_baseline``: where that weighting is among ``weightings``, every other row gets
    each recording's MAE minus the baseline's at the same frame size, with a 95 % paired
    bootstrap interval over the recording's talker turns
    (:func:`~torchdoa.functional.metrics.paired_turn_bootstrap`): whether a recording is
    worse than with the baseline, or within what the turns it holds can tell.
    ``phat_regret``: the fold networks' training loss adds that much of each frame's
    excess over plain PHAT's (:func:`~torchdoa.tuning.weighting_training.weighting_loss`).
    ``choices``: ``(option, values)``, an option of :data:`CHOOSABLE` (read at inference
    only, so one network serves every value) that each fold of a timing with a model
    reading it chooses among ``values`` by a leave-one-recording-out nested in the fold's
    training recordings (a network per pair of held-out recordings, n (n - 1) / 2 more
    trainings; see :func:`_trained_weighting_goods`); the other timings keep
    ``params``'."""
    from ..core.streaming import StreamingDOA, script
    from .latency import stream_recording

    for w in weightings:
        Params(timing=w)  # a clear error for an unknown name
    if get_selector(params.voice).needs_model:
        raise ValueError(f"compare --weightings fits thresholds per fold; the {params.voice} "
                         "selector's model would need training per fold: pick a selector "
                         "without a model (srmr, po, srmr_causal, confidence...)")
    if fit_min_confidence:
        check_gate_fit(params.voice, weightings)
    if len(recordings) < 2:
        raise ValueError("leave-one-recording-out needs at least 2 recordings")
    check_tracker_space(track_space)
    if track_extra and track_candidates < 2:
        raise ValueError("training scenes for the tracker need its per-fold search: give "
                         "track_candidates N >= 2")
    if not front_back_weight >= 0:
        raise ValueError(f"front_back_weight must be >= 0, got {front_back_weight}")
    option, values = choices if choices else ("", ())
    if choices:
        check_choices(option, values, weightings, floor_in_training, len(recordings))
    fs = recordings[0].sample_rate
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    rows = []
    kept_errors = {}  # (weighting, frame_s) -> each recording's (abs errors, turns) kept
    for frame_s in frames:
        for w in weightings:
            p = params.replace(timing=w, frame_s=frame_s)
            chosen: Dict = {}
            if get_weighting(w).needs_model:
                base, decided, folds, chosen = _trained_weighting_goods(
                    recordings, p, weights, objective, lam, weighting_steps, progress,
                    weighting_extra, fit_min_confidence, min_recall, floor_in_training,
                    track_extra, phat_regret, (option, values) if _chooses(w, option) else None)
            else:
                base = [recording_selector_frames(rec, p) for rec in recordings]
                ratios, gates = _decision_inputs(p, recordings, fit_min_confidence)
                ex_base = [recording_selector_frames(rec, p) for rec in track_extra]
                ex_ratios, ex_gates = (_decision_inputs(p, track_extra, fit_min_confidence)
                                       if track_extra else ([], None))
                rules = [fold_rule(p.voice, i, ratios, [b["speech"] for b in base],
                                   [b["error"].square() for b in base], weights, frame_s,
                                   objective, lam, gates, min_recall)
                         for i in range(len(recordings))]
                every = [apply_rule(rule, ratios, gates) for rule in rules]
                decided = [(g[i], rule[2]) for i, (g, rule) in enumerate(zip(every, rules, strict=True))]
                folds = [(base + ex_base, g + apply_rule(rule, ex_ratios, ex_gates))
                         for g, rule in zip(every, rules, strict=True)]
            goods = [g for g, _ in decided]
            fitted = ({rec.id: c for rec, (_, c) in zip(recordings, decided, strict=True)}
                      if fit_min_confidence else {})
            length, _ = frame_geometry(frame_s, p.step, fs)
            r = score_decisions(w, frame_s, length, recordings, base, goods, weights, lam,
                                tolerance_deg, chunk_s)
            mae, kept_errors[w, frame_s] = {}, {}
            for rec, b, g in zip(recordings, base, goods, strict=True):
                kept = g & b["speech"]
                mae[rec.id] = (math.degrees(float(b["error"][kept].abs().mean()))
                               if bool(kept.any()) else math.inf)
                kept_errors[w, frame_s][rec.id] = kept_turn_errors(b["error"], kept, b["times"],
                                                                   rec.labels.start_s, rec.labels.end_s)
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                compute = stream_recording(script(StreamingDOA(p, fs)), recordings[0].audio, fs,
                                           chunk_s).chunk_compute_s * 1e3
            finally:
                torch.set_num_threads(threads)
            tracked = ({}, {}, {})
            if track and track_candidates > 1:
                tracked = nested_tracker_search(recordings, p, folds, track_candidates, track_seed,
                                                progress, false_weight, track_space, track_extra,
                                                front_back_weight)
            elif track:
                tracked = held_out_tracks(recordings, p, base, goods) + ({},)
            _, held_obj = decision_objectives(base, goods, weights, frame_s, lam)
            rows.append(WeightingRow(w, frame_s, r.f1, r.mse, r.mae_deg, r.latency_mean_s,
                                     r.n_onsets, r.n_detected, mae,
                                     float(np.median(compute)), float(np.percentile(compute, 99)),
                                     fitted, *tracked, held_out_objective=float(held_obj[objective]),
                                     chosen_option=option if chosen else "",
                                     chosen_by_recording=chosen.get("by_recording", {}),
                                     choice_scores_by_recording=chosen.get("scores_by_recording", {}),
                                     choice_scores=chosen.get("scores", {}),
                                     choice_deployed=chosen.get("deployed", math.nan)))
            if progress is not None:
                progress(f"{w} at {frame_s:.2f} s: F1 {r.f1:.3f}, MSE {r.mse:.4f}")
    for row in rows:
        if mae_baseline in weightings and row.weighting != mae_baseline:
            ours, theirs = kept_errors[row.weighting, row.frame_s], kept_errors[mae_baseline, row.frame_s]
            row.mae_difference_by_recording = {
                rec.id: list(paired_turn_bootstrap(*ours[rec.id], *theirs[rec.id])) for rec in recordings}
    return rows


#: The options a fold may choose (``compare --choose``): read by a timing with a model at
#: inference alone, so the networks trained for one value serve every value.
CHOOSABLE = ("band_floor", "band_floor_snr", "agree_lags", "disagree_confidence")


def _chooses(weighting: str, option: str) -> bool:
    """Whether the timing ``weighting`` has a model trained per fold and reads
    ``option``, so a fold can choose it."""
    cls = get_weighting(weighting)
    return bool(option) and cls.needs_model and option in cls.options


def check_choices(option: str, values: Sequence[float], weightings: Sequence[str],
                  floor_in_training: bool, n_recordings: int) -> None:
    """A clear error unless a fold can choose ``option`` among ``values``."""
    if option not in CHOOSABLE:
        raise ValueError(f"a fold chooses one of {', '.join(CHOOSABLE)} (options read at "
                         f"inference only), not {option!r}")
    vals = [float(v) for v in values]
    if len(vals) < 2 or len(set(vals)) != len(vals) or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{option} choices must be two or more distinct numbers, got {list(values)}")
    for v in vals:
        Params().replace(**{option: option_value(option, v)})  # the option's own check
    if not any(_chooses(w, option) for w in weightings):
        raise ValueError(f"{option} choices need a timing with a model that reads it "
                         f"(learned_phat, agree_phat_learned_phat...) among the weightings")
    if floor_in_training and option in ("band_floor", "band_floor_snr"):
        raise ValueError(f"{option} choices with the floor in training would train a network "
                         "per choice: choose at inference only")
    if n_recordings < 4:
        raise ValueError("choosing an option per fold needs at least 4 recordings (a "
                         "leave-one-out inside each fold's training recordings, of two or more)")


def option_value(option: str, value: float):
    """``value`` as ``Params``' field ``option`` holds it (an int option as an int; a
    value with a fraction is refused there rather than truncated, so 1.5 is not
    silently 1)."""
    if not isinstance(getattr(Params(), option), int):
        return float(value)
    if float(value) != int(value):
        raise ValueError(f"{option} takes whole numbers, got {value}")
    return int(value)


def held_out_tracks(recordings: Sequence[Recording], p: Params, base: Sequence[Dict],
                    goods: Sequence[torch.Tensor]) -> Tuple[Dict[str, dict], Dict[str, float]]:
    """The tracker's metrics of each recording (its held-out frames ``base``, of
    :func:`~torchdoa.tuning.selector_training.recording_selector_frames`, and good flags
    ``goods``) and their sigma-weighted means: :func:`nested_tracker_search`'s scoring
    with ``p``'s options alone."""
    (per,) = candidates_on_frames([p], recordings, [b["times"] for b in base],
                                  [b["azimuth"] for b in base], [b["confidence"] for b in base], goods)
    return ({rec.id: m for rec, m in zip(recordings, per, strict=True)},
            weighted_track_metrics(per, [r.weight for r in recordings]))


def check_tracker_space(space: TrackSpace) -> None:
    """A space of the tracker's own options: the folds fit the thresholds and the gate,
    and the model is trained at one framing, so a ``[track]`` table that also searches
    the framing, the thresholds or the selector is refused."""
    extra = [k for k, v in (("frame_s", space.frame_s), ("step", space.step), ("low", space.low),
                            ("width", space.width), ("voice", space.voice)) if v]
    if extra:
        raise ValueError(f"the tracker space of compare holds the tracker's options alone (the "
                         f"folds fit the thresholds and the gate at the compared framing); "
                         f"leave out {', '.join(extra)}")


def nested_tracker_search(recordings: Sequence[Recording], p: Params,
                          folds: Sequence[Tuple[List[Dict], List[torch.Tensor]]], n: int,
                          seed: int = 0, progress: Optional[Callable[[str], None]] = None,
                          false_weight: float = 1.0, space: TrackSpace = TRACKER_SPACE,
                          extra: Sequence[Recording] = (), front_back_weight: float = 0.0
                          ) -> Tuple[Dict[str, dict], Dict[str, float], Dict[str, dict]]:
    """The tracker's options searched inside each fold: ``folds[i]`` holds the frames
    (:func:`~torchdoa.tuning.selector_training.recording_selector_frames`) and good flags
    under fold ``i``'s model and rule of every recording, then of each ``extra`` one
    (training scenes, never held out); ``n`` candidates of ``space``
    (:func:`check_tracker_space`; ``p``'s options first) are scored on
    them, fold ``i`` takes the lowest sigma-weighted
    :func:`~torchdoa.tuning.track.track_cost` (with ``false_weight`` and
    ``front_back_weight``) on its training recordings and the extra ones, and recording
    ``i`` is scored under it. Returns each recording's held-out metrics, their
    sigma-weighted means, and each fold's chosen options."""
    check_tracker_space(space)
    candidates = sample_candidates(space, n, p, seed)
    everything = list(recordings) + list(extra)
    weights = [r.weight for r in everything]
    per, chosen = {}, {}
    for i, (frames, goods) in enumerate(folds):
        if len(frames) != len(everything) or len(goods) != len(everything):
            raise ValueError(f"fold {i} holds {len(frames)} recordings' frames, expected "
                             f"{len(everything)} (the recordings, then the extra ones)")
        metrics = candidates_on_frames(candidates, everything, [b["times"] for b in frames],
                                       [b["azimuth"] for b in frames],
                                       [b["confidence"] for b in frames], goods)
        others = [j for j in range(len(everything)) if j != i]
        pick = min(range(len(candidates)), key=lambda c: weighted_cost(metrics[c], weights, others,
                                                                  false_weight, front_back_weight))
        rec = recordings[i]
        per[rec.id] = metrics[pick][i]
        chosen[rec.id] = {f"track_{k}": getattr(candidates[pick], f"track_{k}")
                          for k in list(TRACK_OPTIONS) + ["birth_count"]}
        if progress is not None:
            progress(f"{p.timing} at {p.frame_s:.2f} s: tracker of fold {i + 1}/{len(folds)} "
                     f"searched ({n} candidates; {rec.id} held out: coverage "
                     f"{per[rec.id]['coverage']:.3f})")
    held = [per[r.id] for r in recordings]
    return per, weighted_track_metrics(held, weights[:len(recordings)]), chosen


def _decision_inputs(p: Params, recordings: Sequence[Recording], fit_min_confidence: bool,
                     weighting: Optional[torch.nn.Module] = None
                     ) -> Tuple[List[torch.Tensor], Optional[List[torch.Tensor]]]:
    """What :func:`fold_decision` fits from: each recording's ratio of ``p``'s selector
    (with the timing's model ``weighting``), and with ``fit_min_confidence`` the gate's
    confidence too (:func:`gate_inputs`)."""
    if fit_min_confidence:
        return gate_inputs(p, recordings, weighting)
    pipe = Pipeline(p, recordings[0].sample_rate, weighting=weighting)
    with torch.no_grad():
        return [pipe.features(rec.audio)[1].double() for rec in recordings], None


def _trained_weighting_goods(recordings: Sequence[Recording], p: Params, weights: torch.Tensor,
                             objective: str, lam: float, steps: int,
                             progress: Optional[Callable[[str], None]],
                             extra: Sequence[Recording] = (), fit_min_confidence: bool = False,
                             min_recall: float = 0.0, floor_in_training: bool = False,
                             track_extra: Sequence[Recording] = (), phat_regret: float = 0.0,
                             choices: Optional[Tuple[str, Sequence[float]]] = None
                             ) -> Tuple[List[Dict], List[Tuple[torch.Tensor, float]],
                                        List[Tuple[List[Dict], List[torch.Tensor]]], Dict]:
    """Each recording's frames under the model trained without it, and its good flags
    and fitted gate (:func:`fold_decision`) under thresholds fitted on the fold's
    training recordings (their errors under the fold's model; their ratios too where
    the selector reads the model's own confidence or the gate is fitted); and per fold
    every recording's frames under its model and good flags under its rule, then those of
    each ``track_extra`` recording (the fold's rule applied to them, never fitted on them).

    ``choices`` ``(option, values)``: each fold picks its ``option`` among ``values`` by a
    leave-one-recording-out nested in its training recordings (networks and rules fitted
    without both the fold's and the inner held-out recording, the inner held-out
    selections scored together by ``objective``), so the
    held-out recording reaches neither the network, the thresholds nor the choice. The
    last value returned then holds each fold's choice and scores, every choice's outer
    held-out objective and the choice it picks (what a deployment takes); else ``{}``."""
    from ..tuning.weighting_training import fit_weighting

    per_fold = fit_min_confidence or reads_timing_confidence(p)
    shared = None if per_fold else _decision_inputs(p, recordings, False)
    ex_shared = (None if per_fold or not track_extra
                 else _decision_inputs(p, track_extra, False))

    def train(without: Sequence[int]):
        return fit_weighting([r for j, r in enumerate(recordings) if j not in without], p,
                             [p.frame_s], steps=steps, extra=extra,
                             band_floor=p.band_floor if floor_in_training else 0.0,
                             phat_regret=phat_regret,
                             floor_snr=p.band_floor_snr if floor_in_training else 0.0)

    def decide(q: Params, net, held: int, among: Sequence[int]):
        """Frames of every recording under ``net`` at ``q``, and the good flags under the
        rule fitted on ``among`` but ``held`` (indices into ``recordings``), with the rule."""
        fold = [recording_selector_frames(r, q, net) for r in recordings]
        ratios, gates = shared if shared is not None else _decision_inputs(
            q, recordings, fit_min_confidence, net)
        pick = list(among)
        sub_gates = [gates[k] for k in pick] if gates is not None else None
        rule = fold_rule(q.voice, pick.index(held), [ratios[k] for k in pick],
                         [fold[k]["speech"] for k in pick], [fold[k]["error"].square() for k in pick],
                         weights[pick], q.frame_s, objective, lam, sub_gates, min_recall)
        return fold, ratios, gates, rule, apply_rule(rule, ratios, gates)

    everyone = range(len(recordings))
    nets = {}
    inner = {}  # (pair of held-out indices, choice) -> (frames, good flags) of every recording
    chosen: Dict = {}
    option, values = choices if choices else ("", ())
    if choices:
        for a in everyone:
            for b in range(a + 1, len(recordings)):
                nets[a, b] = train((a, b))
                if progress is not None:
                    progress(f"{p.timing} at {p.frame_s:.2f} s: network without "
                             f"{recordings[a].id} and {recordings[b].id} trained")
        chosen = {"by_recording": {}, "scores_by_recording": {}}
    base, decided, folds, outer = [], [], [], {}
    for i in everyone:
        net = train((i,))
        q = p
        decision = None
        if choices:
            scores, outer_decisions = {}, {}
            others = [k for k in everyone if k != i]
            for beta in values:
                qb = p.replace(**{option: option_value(option, beta)})
                held_frames, held_goods = [], []
                for j in others:
                    key = (min(i, j), max(i, j))
                    # the rule is fitted without i and j either way, so (i, j) and (j, i) share it
                    if (key, beta) not in inner:
                        fold, _, _, _, goods = decide(qb, nets[key], j, others)
                        inner[key, beta] = (fold, goods)
                    fold, goods = inner[key, beta]
                    held_frames.append(fold[j])
                    held_goods.append(goods[j])
                _, obj = decision_objectives(held_frames, held_goods, weights[others], p.frame_s, lam)
                scores[f"{beta:g}"] = float(obj[objective])
                # every choice's outer fold, for the deployment's choice
                outer_decisions[beta] = decide(qb, net, i, everyone)
                fold, goods = outer_decisions[beta][0], outer_decisions[beta][4]
                outer.setdefault(f"{beta:g}", []).append((fold[i], goods[i]))
            # ties go to the first listed
            best = min(values, key=lambda b: scores[f"{b:g}"])
            q = p.replace(**{option: option_value(option, best)})
            decision = outer_decisions[best]
            chosen["by_recording"][recordings[i].id] = float(best)
            chosen["scores_by_recording"][recordings[i].id] = scores
        fold, ratios, gates, rule, goods = decision if decision is not None else decide(q, net, i, everyone)
        base.append(fold[i])
        decided.append((goods[i], rule[2]))
        if track_extra:
            ex_ratios, ex_gates = ex_shared if ex_shared is not None else _decision_inputs(
                q, track_extra, fit_min_confidence, net)
            fold = fold + [recording_selector_frames(r, q, net) for r in track_extra]
            goods = goods + apply_rule(rule, ex_ratios, ex_gates)
        folds.append((fold, goods))
        if progress is not None:
            picked = f", {option} {getattr(q, option):g} chosen" if choices else ""
            progress(f"{p.timing} at {p.frame_s:.2f} s: fold {i + 1}/{len(recordings)} trained{picked}")
    if choices:
        chosen["scores"] = {k: float(decision_objectives([f for f, _ in v], [g for _, g in v], weights,
                                                         p.frame_s, lam)[1][objective])
                            for k, v in outer.items()}
        chosen["deployed"] = float(min(values, key=lambda b: chosen["scores"][f"{b:g}"]))
    return base, decided, folds, chosen


def deployed_params(recordings: Sequence[Recording], p: Params, objective: str = "joint",
                    lam: float = 0.5, fit_min_confidence: bool = False,
                    min_recall: float = 0.0) -> Params:
    """``p`` with its thresholds (and with ``fit_min_confidence`` its gate) fitted on
    every recording by the rule each fold of :func:`compare_weightings` uses, its timing
    with the model it names (``weighting_model``, default the packaged one): what a user
    deploys after the comparison (``compare --write-config``). A probability selector
    keeps ``p > 0.5``."""
    from ..tuning.thresholds import fit_gated_thresholds, fit_thresholds

    if fit_min_confidence:
        check_gate_fit(p.voice, [p.timing])
    base = [recording_selector_frames(rec, p) for rec in recordings]
    speech, sq = [b["speech"] for b in base], [b["error"].square() for b in base]
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    ratios, gates = _decision_inputs(p, recordings, fit_min_confidence)
    if gates is not None:
        low, high, c = fit_gated_thresholds(ratios, gates, speech, sq, weights, p.frame_s,
                                            objective, lam, min_recall=min_recall)
        p = p.replace(min_confidence=c)
    elif get_selector(p.voice).probability:
        low, high = DECISION
    else:
        low, high = fit_thresholds(ratios, speech, sq, weights, p.frame_s, objective, lam,
                                   min_recall=min_recall)
    return p.replace(low=max(low, 0.0), high=min(high, OPEN_HIGH))


def deployed_tracker(recordings: Sequence[Recording], p: Params, n: int, seed: int = 0,
                     track_space: TrackSpace = TRACKER_SPACE, false_weight: float = 1.0,
                     front_back_weight: float = 0.0, extra: Sequence[Recording] = ()
                     ) -> Tuple[Params, TrackSearch]:
    """``p`` (a deployed configuration: :func:`deployed_params`) with the tracker options
    that :func:`nested_tracker_search`'s rule picks on every recording and the ``extra``
    ones at once: the same ``n`` candidates of ``track_space`` (``seed``), the lowest
    sigma-weighted :func:`~torchdoa.tuning.track.track_cost`, on the frames ``p``'s own
    model and thresholds select (``compare --write-config --track-candidates N``; the
    folds' choices are the held-out figure, this one is what a user deploys). Returns the
    configuration and the search (its in-sample metrics)."""
    check_tracker_space(track_space)
    found = track_search(recordings, p, track_space, n, seed=seed, false_weight=false_weight,
                         front_back_weight=front_back_weight, extra=extra)
    # A tracker-only space draws p with its tracker options replaced, nothing else.
    return found.candidates[found.best].replace(track=True), found
