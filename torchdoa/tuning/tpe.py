"""TPE over the paper's Table 2 (optuna's ask/tell), in storage that resumes and is
shared by processes.

On the grid's frame and step values, each (framing, voice, timing, options) a trial
lands on is computed once on its frame size's lattice (:mod:`torchdoa.tuning.lattice`)
and sorted into the tables of :mod:`torchdoa.functional.counts`, so a trial that
lands on a framing seen before costs two ``searchsorted`` per recording.

With folds (``--validate``) a trial draws no thresholds: they are fitted on each
fold's training recordings over the space's threshold grid, by the grid's rule (F1 and
recall floors, pairs chosen by their neighbours' mean), and the trial's value is its
held-out objective (:func:`torchdoa.tuning.validation.cross_validate`), as the grid
ranks its configurations. ``one_se`` chooses among the trials as the grid's ranking
does: the highest held-out F1 within one standard error of the best value.
"""
import math
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from tqdm.auto import tqdm

from ..core.frame_model import FrameModel
from ..core.pipeline import Pipeline
from ..functional.counts import counts_from_tables, sorted_tables
from ..functional.framing import FrameGeometry, frame_geometry, num_frames
from ..functional.itd import max_lag
from ..functional.metrics import objectives_from_counts
from ..io.config import Params, SearchSpace
from ..io.dataset import Recording
from ..selectors import get_selector
from ..weightings import get_weighting
from .grid import step_errors, threshold_pairs
from .lattice import lattice_cache, lattice_step, step_lattice, step_ratio
from .storage import HEARTBEAT_S, Heartbeat, fail_stale, open_storage
from .validation import (
    cross_validate,
    fold_fits,
    held_out_spread,
    one_se_choice,
    one_se_summary,
    pair_neighbours,
)


def normal_quantile(q: float, mean: float, std: float) -> float:
    """The ``q``-quantile of ``normal(mean, std)``: TPE samples ``q`` on (0, 1)."""
    return NormalDist(mean, std).inv_cdf(q)


@dataclass
class TPEResult:
    best_params: Params
    best_value: float
    n_evaluated: int
    wall_s: float
    trials: list
    n_framings: int = 0  # (frame, step) pairs the trials landed on (on the grid)
    # With folds: the best trial's thresholds fitted on each fold's training recordings.
    fold_thresholds: Optional[List[Tuple[float, float]]] = None
    # With one_se: what the rule saw (the grid's GridResult.one_se_summary keys, "within"
    # counting trials).
    one_se: Optional[Dict[str, float]] = None


def suggest_options(trial, space: SearchSpace, voice: str, timing: str) -> dict:
    """The space's ``options`` that the trial's timing or voice declares, each drawn
    uniform (or log-uniform) on its range; the others are not drawn (optuna's
    define-by-run), so they do not split the trials of methods that ignore them."""
    declared = set(get_weighting(timing).options) | set(get_selector(voice).options)
    return {name: trial.suggest_float(name, lo, hi, log=log)
            for name, lo, hi, log in space.options if name in declared}


def option_key(kw: dict, space: SearchSpace) -> tuple:
    """The trial's option values, sorted by name: with the framing, voice and timing,
    what its features depend on."""
    names = {o[0] for o in space.options}
    return tuple(sorted((k, v) for k, v in kw.items() if k in names))


def suggest_params(trial, space: SearchSpace, on_grid: bool = True,
                   thresholds: bool = True) -> dict:
    """Table 2's TPE priors. frame_s and step are uniform over their range: on the
    grid's values (``on_grid``, every 0.05, so trials share their framings' features)
    or continuous. optuna has no normal prior, so low and high are drawn as normal
    quantiles: TPE models ``q`` uniform on (0, 1) and ``low = mean + std Phi^-1(q)`` is
    distributed exactly normal(3, 3) under the prior (as hyperopt's ``hp.normal``);
    ``0 < low < high`` is a constraint (violations score ``+inf``). Without
    ``thresholds`` (cross-validated trials) low and high are not drawn."""
    voice = trial.suggest_categorical("voice", list(space.voice))
    timing = trial.suggest_categorical("timing", list(space.timing))
    if on_grid:
        frame_s = round(trial.suggest_float("frame_s", space.frame_s[0], space.frame_s[1],
                                            step=space.frame_s[2]), 10)
        step = round(trial.suggest_float("step", space.step[0], space.step[1],
                                         step=space.step[2]), 10)
    else:
        frame_s = trial.suggest_float("frame_s", space.frame_s[0], space.frame_s[1])
        step = trial.suggest_float("step", space.step[0], space.step[1])
    kw = dict(voice=voice, timing=timing, frame_s=frame_s, step=step)
    kw.update(suggest_options(trial, space, voice, timing))
    if not thresholds:
        return kw
    eps = 1e-9
    q_low = trial.suggest_float("low_q", eps, 1 - eps)
    q_high = trial.suggest_float("high_q", eps, 1 - eps)
    low = normal_quantile(q_low, *space.low_prior)
    high = normal_quantile(q_high, *space.high_prior)
    trial.set_user_attr("low", low)
    trial.set_user_attr("high", high)
    return dict(kw, low=low, high=high)


class GridTables:
    """The sorted tables of every (framing, voice, timing, options) the trials have
    landed on, each computed once from its frame size's lattice caches (one per
    recording).

    With ``folds`` a trial's value is its held-out objective, the thresholds fitted on
    each fold's training recordings over the space's threshold grid (``min_f1``,
    ``min_recall`` and ``smooth_pairs`` as the grid's); :attr:`fits` keeps, per trial
    key, the pair fitted on all recordings, each fold's pick, and the held-out standard
    error and F1 the one-standard-error rule reads.
    """

    def __init__(self, recordings: Sequence[Recording], space: SearchSpace, base: Params,
                 folds: Optional[Sequence[Sequence[int]]] = None, min_f1: float = 0.0,
                 min_recall: float = 0.0, smooth_pairs: int = 0):
        self.recordings = list(recordings)
        self.space = space
        self.base = base
        self.fs = recordings[0].sample_rate
        self.max_lag = max_lag(base.ear_distance_m, self.fs, base.c)
        self.weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
        self.folds = [list(f) for f in folds] if folds else None
        self.min_f1 = min_f1
        self.min_recall = min_recall
        self.pairs = threshold_pairs(space) if self.folds else None
        self.neighbours = (pair_neighbours(self.pairs, smooth_pairs)
                           if self.folds and smooth_pairs else None)
        self.caches: Dict[float, list] = {}  # frame size -> a LatticeCache per recording
        self.models: Dict[tuple, FrameModel] = {}  # (frame size, options) -> its methods
        self.tables: Dict[tuple, list] = {}  # (frame, step, voice, timing, options) -> per rec
        self.fits: Dict[tuple, dict] = {}

    def key(self, kw: dict) -> tuple:
        return (kw["frame_s"], kw["step"], kw["voice"], kw["timing"], option_key(kw, self.space))

    def n_framings(self) -> int:
        return len({key[:2] for key in self.tables})

    def fill(self, kws: List[dict], pool) -> None:
        """Compute the tables of the framings of ``kws`` not seen before."""
        for kw in kws:
            key = self.key(kw)
            if key in self.tables:
                continue
            length, hop = frame_geometry(kw["frame_s"], kw["step"], self.fs)
            if length <= self.max_lag:
                self.tables[key] = []
                continue
            self._model(kw["frame_s"], kw["step"], key[-1])  # before the threads share it
            self.tables[key] = list(pool.map(lambda i, kw=kw, n=length, h=hop: self._one(i, kw, n, h),
                                             range(len(self.recordings))))

    def _model(self, frame_s: float, step: float, options: tuple) -> FrameModel:
        geometry = FrameGeometry.of(frame_s, step, self.fs, self.max_lag, self.base.history_s)
        if frame_s not in self.caches:
            lattice = step_lattice(frame_s, list(self.space.grid("step")) + [step], self.fs)[2]
            self.caches[frame_s] = [lattice_cache(r, r.audio.float(), geometry.frame_length,
                                                  lattice) for r in self.recordings]
        if (frame_s, options) not in self.models:
            self.models[(frame_s, options)] = FrameModel(
                geometry, list(self.space.timing), list(self.space.voice),
                self.base.replace(**dict(options)))
        return self.models[(frame_s, options)]

    def _one(self, i: int, kw: dict, length: int, hop: int) -> Dict[str, torch.Tensor]:
        model = self._model(kw["frame_s"], kw["step"], option_key(kw, self.space))
        rec, cache = self.recordings[i], self.caches[kw["frame_s"]][i]
        if hop % cache.lattice:
            raise ValueError(f"step {kw['step']} is off the lattice of {cache.lattice} samples")
        m = hop // cache.lattice
        n = num_frames(rec.audio.size(-1), length, hop)
        tau, rows = lattice_step(cache, m, n, model, [kw["timing"]], [kw["voice"]])
        ratio = step_ratio(cache, model, kw["voice"], rows[0], hop)
        speech, sq = step_errors(rec, tau, length, hop, self.base)
        return sorted_tables(ratio, speech, sq)

    def value(self, kw: dict, objective: str, lam: float) -> float:
        """The objective of one trial from its framing's tables (held out with folds)."""
        per_rec = self.tables[self.key(kw)]
        if self.folds is not None:
            return self._held_out(kw, per_rec, objective, lam)
        if not per_rec or not 0 < kw["low"] < kw["high"]:
            return math.inf
        low, high = torch.tensor([kw["low"]]), torch.tensor([kw["high"]])
        counts = [counts_from_tables(tabs, low, high) for tabs in per_rec]
        obj = objectives_from_counts(torch.cat([c["n_good"] for c in counts]),
                                     torch.stack([c["n_speech"] for c in counts]),
                                     torch.cat([c["tp"] for c in counts]),
                                     torch.cat([c["sse"][0] for c in counts]),
                                     self.weights, kw["frame_s"], lam)
        return float(obj[objective])

    def _held_out(self, kw: dict, per_rec: list, objective: str, lam: float) -> float:
        if not per_rec:
            return math.inf
        low, high = self.pairs[:, 0], self.pairs[:, 1]
        counts = [counts_from_tables(tabs, low, high) for tabs in per_rec]
        stacked = {"n_good": torch.stack([c["n_good"] for c in counts], -1),
                   "tp": torch.stack([c["tp"] for c in counts], -1),
                   "sse": torch.stack([c["sse"][0] for c in counts], -1),
                   "n_speech": torch.stack([c["n_speech"] for c in counts])}
        cv = cross_validate(stacked, self.weights, kw["frame_s"], lam, self.folds,
                            self.min_f1, self.min_recall, self.neighbours)[objective]
        # The pair a user would deploy: fitted on every recording, by the same rule.
        full, value = fold_fits(stacked["n_good"], stacked["n_speech"], stacked["tp"],
                                stacked["sse"], self.weights, kw["frame_s"], lam, [[]],
                                self.min_f1, self.min_recall, self.neighbours)
        se, f1 = held_out_spread(cv, objective, self.weights)
        self.fits[self.key(kw)] = {"pair": int(full[objective][0]),
                                   "picks": cv["picks"].tolist(), "se": float(se), "f1": float(f1)}
        return float(cv[objective]) if bool(torch.isfinite(value[objective]).all()) else math.inf

    def fit(self, kw: dict, objective: str, lam: float) -> dict:
        """:attr:`fits` of a trial, computed where this process has not (a trial of an
        earlier run of the study)."""
        if self.key(kw) not in self.fits:
            with ThreadPoolExecutor(1) as pool:
                self.fill([kw], pool)
            self.value(kw, objective, lam)
        return self.fits[self.key(kw)]

    def thresholds(self, kw: dict) -> Tuple[Tuple[float, float], List[Tuple[float, float]]]:
        """With folds: the trial's pair fitted on all recordings, and each fold's."""
        fit = self.fits[self.key(kw)]
        pair = tuple(float(v) for v in self.pairs[fit["pair"]])
        return pair, [tuple(float(v) for v in self.pairs[p]) for p in fit["picks"]]


def _ask(study, n: int, heart: Heartbeat) -> list:
    """``n`` asked trials, each beating as soon as it exists: optuna never fails a
    RUNNING trial that has no heartbeat, so the window between a trial's creation and
    its first beat is kept to one call. (optuna warns that heartbeats are meant for
    Study.optimize; the :class:`Heartbeat` thread keeps them beating here.)"""
    trials = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Heartbeat of storage")
        for _ in range(n):
            trials.append(study.ask())
            heart.trials = trials
            heart.beat([trials[-1]])
    return trials


def _batch_values(trials, space, grid, pool, recordings, base, objective, lam, on_grid,
                  folds) -> List[float]:
    """The values of a batch of asked trials (their thresholds' user attributes set)."""
    suggested = [suggest_params(trial, space, on_grid, thresholds=not folds) for trial in trials]
    if grid is None:
        return list(pool.map(lambda kw: evaluate_trial(recordings, base, kw, objective, lam),
                             suggested))
    grid.fill(suggested, pool)
    values = [grid.value(kw, objective, lam) for kw in suggested]
    if folds:
        for trial, kw, v in zip(trials, suggested, values, strict=True):
            if math.isfinite(v):
                (low, high), _ = grid.thresholds(kw)
                trial.set_user_attr("low", low)
                trial.set_user_attr("high", high)
    return values


def study_name_for(recordings: Sequence[Recording], objective: str, space: SearchSpace,
                   base: Params, lam: float, folds, min_f1: float, on_grid: bool,
                   min_recall: float = 0.0, smooth_pairs: int = 0) -> str:
    """``torchdoa-`` and 12 hex digits of a hash of the search problem: the recordings
    (ids, lengths, weights, labels and the sum of their samples), the objective, lambda,
    the space, the base parameters, the folds, the threshold rule (``min_f1``, and
    ``min_recall`` and ``smooth_pairs`` where set) and ``on_grid``. A trial's value
    means something only within one problem, and every study in a storage file shares
    its name space (a journal in the working directory by default)."""
    import hashlib
    import json

    recs = [[r.id, int(r.audio.shape[-1]), r.sample_rate, float(r.weight), r.labels.rows(),
             round(float(r.audio.double().sum()), 6)] for r in recordings]
    problem = {"recordings": recs, "objective": objective, "lam": lam, "space": repr(space),
               "base": base.to_dict(), "folds": [list(f) for f in folds] if folds else None,
               "min_f1": min_f1, "on_grid": on_grid}
    # Only where set, so the studies of the rule before them keep their names.
    if min_recall:
        problem["min_recall"] = min_recall
    if smooth_pairs:
        problem["smooth_pairs"] = smooth_pairs
    digest = hashlib.sha256(json.dumps(problem, sort_keys=True, default=str).encode()).hexdigest()
    return f"torchdoa-{digest[:12]}"


def evaluate_trial(recordings: Sequence[Recording], base: Params, kw: dict, objective: str,
                   lam: float) -> float:
    """A trial's objective by the pipeline (continuous frame and step)."""
    if not 0 < kw["low"] < kw["high"]:
        return math.inf
    try:
        return Pipeline(base.replace(**kw), recordings[0].sample_rate).evaluate(
            recordings, lam).objectives[objective]
    except ValueError:
        return math.inf


def tpe_search(recordings: Sequence[Recording], objective: str = "joint_reg",
               space: SearchSpace = SearchSpace(), base: Params = Params(), lam: float = 0.5,
               n_trials: int = 1000, seed: int = 0, storage: Optional[str] = None,
               study_name: Optional[str] = None, batch: int = 4, progress: bool = True,
               on_grid: bool = True, folds: Optional[Sequence[Sequence[int]]] = None,
               min_f1: float = 0.0, until: Optional[int] = None,
               heartbeat_s: int = HEARTBEAT_S, min_recall: float = 0.0,
               smooth_pairs: int = 0, one_se: bool = False) -> TPEResult:
    """TPE over Table 2 (and the space's ``options``) with optuna's ask/tell, ``batch``
    trials asked together.

    ``on_grid``: frame and step on the grid's values; each framing's features (every
    voice and timing of the space) are computed once, by threads over the recordings,
    and sorted into :func:`sorted_tables`, so a trial that lands on a framing seen
    before costs two ``searchsorted`` per recording (the value is the one
    :class:`~torchdoa.pipeline.Pipeline` gives). Continuous frame and step evaluate
    each trial with the pipeline, the batch's trials side by side.

    ``folds`` (on the grid only): each trial's value is its cross-validated objective,
    its thresholds fitted per fold (:class:`GridTables`, under ``min_f1``,
    ``min_recall`` and ``smooth_pairs`` as the grid's); the chosen trial's parameters
    carry the pair fitted on all recordings, and ``fold_thresholds`` each fold's. The
    chosen trial is the best one, or with ``one_se`` the one of the highest held-out F1
    among the trials within one standard error of the best
    (:func:`~torchdoa.tuning.validation.one_se_choice`, as the grid's ranking).

    The study lives in ``storage`` so it resumes after a crash and can be shared by
    several workers; its name is ``study_name`` or, by default, :func:`study_name_for`
    the problem (recordings, objective, space, base parameters, folds), so a rerun of the
    same search resumes it and a search of other recordings never mixes its trials in;
    ``n_trials`` counts the trials this call adds, ``until`` instead
    runs until the study holds that many completed trials (every worker's and every
    earlier run's). On a database the running trials beat every ``heartbeat_s``
    seconds, and trials of a dead worker are marked failed at the start and after each
    batch."""
    import optuna

    if folds and not on_grid:
        raise ValueError("cross-validated TPE fits thresholds from the grid's tables: use "
                         "frame and step on the grid (no --continuous)")
    if (one_se or min_recall or smooth_pairs) and not folds:
        raise ValueError("one_se, min_recall and smooth_pairs are rules of the cross-validated "
                         "TPE's threshold fits and choice: they need folds (--validate)")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    t0 = time.perf_counter()
    sampler = optuna.samplers.TPESampler(seed=seed)
    if study_name is None:
        study_name = study_name_for(recordings, objective, space, base, lam, folds, min_f1, on_grid,
                                    min_recall, smooth_pairs)
    store = open_storage(storage, study_name, heartbeat_s)
    study = optuna.create_study(study_name=study_name, storage=store, sampler=sampler,
                                direction="minimize", load_if_exists=True)
    grid = GridTables(recordings, space, base, folds, min_f1, min_recall, smooth_pairs) if on_grid else None

    def remaining() -> int:
        if until is None:
            return n_trials - done
        complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        return until - len(complete)

    done = 0
    bar = tqdm(total=n_trials if until is None else max(remaining(), 0),
               desc=f"tpe: {objective}", unit="trial", disable=not progress)
    threads = torch.get_num_threads()
    # Recordings (grid) or trials (continuous) run side by side, one intra-op thread each.
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(threads) as pool, Heartbeat(store) as heart:
            if heart.enabled:
                fail_stale(study)  # a dead worker's RUNNING trials
            while remaining() > 0:
                trials = _ask(study, min(batch, remaining()), heart)
                values = _batch_values(trials, space, grid, pool, recordings, base, objective,
                                       lam, on_grid, folds)
                for trial, value in zip(trials, values, strict=True):
                    study.tell(trial, value)
                heart.trials = []
                if heart.enabled:
                    fail_stale(study)
                done += len(trials)
                bar.update(len(trials))
                if grid is not None:
                    bar.set_postfix(framings=grid.n_framings())
    finally:
        torch.set_num_threads(threads)
        bar.close()
    finished = [t for t in study.trials if t.value is not None]
    best = min(finished, key=lambda t: t.value)
    if folds and not math.isfinite(best.value):
        raise ValueError(f"no trial of {len(finished)} gave a finite {objective}: every one "
                         "left a recording without a good speech frame")
    summary = None
    if one_se:
        best, summary = _one_se_trial(finished, space, grid, objective, lam)
    best_params, best_value, fold_thresholds = _chosen(best, space, base, grid, folds, objective,
                                                       lam)
    return TPEResult(best_params, best_value, done, time.perf_counter() - t0, finished,
                     grid.n_framings() if grid is not None else 0, fold_thresholds, summary)


def _trial_kw(trial, space: SearchSpace) -> dict:
    """A finished trial's configuration, as :class:`GridTables` keys it."""
    p = trial.params
    options = {o[0]: p[o[0]] for o in space.options if o[0] in p}
    return dict(voice=p["voice"], timing=p["timing"], frame_s=round(p["frame_s"], 10),
                step=round(p["step"], 10), **options)


def _one_se_trial(finished, space: SearchSpace, grid: GridTables, objective: str, lam: float):
    """The trial the one-standard-error rule takes among ``finished`` and what it saw
    (:func:`~torchdoa.tuning.validation.one_se_summary`)."""
    fits = [grid.fit(_trial_kw(t, space), objective, lam) for t in finished]
    values = torch.tensor([t.value for t in finished], dtype=torch.float64)
    se = torch.tensor([f["se"] for f in fits], dtype=torch.float64)
    f1 = torch.tensor([f["f1"] for f in fits], dtype=torch.float64)
    return finished[int(one_se_choice(values, se, f1))], one_se_summary(values, se, f1)


def _chosen(trial, space: SearchSpace, base: Params, grid: Optional[GridTables], folds,
            objective: str, lam: float):
    """The chosen trial's parameters (options and thresholds included), its value and,
    with folds, each fold's thresholds."""
    kw = _trial_kw(trial, space)
    best_params = base.replace(**kw, low=trial.user_attrs["low"], high=trial.user_attrs["high"])
    fold_thresholds = None
    if folds and grid is not None:
        grid.fit(kw, objective, lam)  # a trial of an earlier run of the study
        fold_thresholds = grid.thresholds(kw)[1]
    return best_params, trial.value, fold_thresholds


def nested_tpe(recordings: Sequence[Recording], objective: str, space: SearchSpace,
               base: Params, folds: Sequence[Sequence[int]], lam: float = 0.5,
               n_trials: int = 200, seed: int = 0, min_f1: float = 0.0,
               progress: bool = True, min_recall: float = 0.0, smooth_pairs: int = 0,
               one_se: bool = False) -> List[Params]:
    """Nested cross-validation of the cross-validated TPE: for each outer fold, the
    parameters (thresholds included) that a leave-one-recording-out TPE of
    ``n_trials`` on the other recordings alone chooses. Scoring each fold's held-out
    recordings with its choice is an honest estimate of the whole procedure: neither
    the trials' proposals nor the choice saw them. The threshold rule and ``one_se`` are
    :func:`tpe_search`'s.

    Returns one :class:`Params` per outer fold. Costs ``len(folds)`` searches.
    """
    import tempfile

    chosen = []
    for f, held in enumerate(folds):
        train = [r for i, r in enumerate(recordings) if i not in held]
        with tempfile.TemporaryDirectory() as tmp:
            res = tpe_search(train, objective, space, base, lam, n_trials, seed,
                             str(Path(tmp) / "nested.journal"), f"nested-{f}",
                             progress=progress, folds=[[j] for j in range(len(train))],
                             min_f1=min_f1, min_recall=min_recall, smooth_pairs=smooth_pairs,
                             one_se=one_se)
        chosen.append(res.best_params)
    return chosen
