"""TPE over the paper's Table 2 (optuna's ask/tell), in storage that resumes and is
shared by processes.

On the grid's frame and step values, each (framing, voice, timing) a trial lands on
is computed once on its frame size's lattice (:mod:`torchdoa.tuning.lattice`) and
sorted into the tables of :mod:`torchdoa.functional.counts`, so a trial that lands
on a framing seen before costs two ``searchsorted`` per recording.
"""
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Dict, List, Optional, Sequence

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
from .grid import step_errors
from .lattice import lattice_cache, lattice_step, step_lattice, step_ratio


def normal_quantile(q: float, mean: float, std: float) -> float:
    """The ``q``-quantile of ``normal(mean, std)``: TPE samples ``q`` on (0, 1)."""
    return NormalDist(mean, std).inv_cdf(q)


def open_storage(storage: Optional[str], study: str):
    """An optuna storage: a journal file by default (resumable, shared by processes on
    one file system), or any optuna storage URL (``sqlite:///``, ``postgresql://``...)."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    if storage is None:
        storage = f"{study}.journal"
    if "://" not in storage:
        return JournalStorage(JournalFileBackend(str(Path(storage))))
    return optuna.storages.get_storage(storage)


@dataclass
class TPEResult:
    best_params: Params
    best_value: float
    n_evaluated: int
    wall_s: float
    trials: list
    n_framings: int = 0  # (frame, step) pairs the trials landed on (on the grid)


def suggest_params(trial, space: SearchSpace, on_grid: bool = True) -> dict:
    """Table 2's TPE priors. frame_s and step are uniform over their range: on the
    grid's values (``on_grid``, every 0.05, so trials share their framings' features)
    or continuous. optuna has no normal prior, so low and high are drawn as normal
    quantiles: TPE models ``q`` uniform on (0, 1) and ``low = mean + std Phi^-1(q)`` is
    distributed exactly normal(3, 3) under the prior (as hyperopt's ``hp.normal``);
    ``0 < low < high`` is a constraint (violations score ``+inf``)."""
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
    eps = 1e-9
    q_low = trial.suggest_float("low_q", eps, 1 - eps)
    q_high = trial.suggest_float("high_q", eps, 1 - eps)
    low = normal_quantile(q_low, *space.low_prior)
    high = normal_quantile(q_high, *space.high_prior)
    trial.set_user_attr("low", low)
    trial.set_user_attr("high", high)
    return dict(voice=voice, timing=timing, frame_s=frame_s, step=step, low=low, high=high)


class GridTables:
    """The sorted tables of every (framing, voice, timing) the trials have landed on,
    each computed once from its frame size's lattice caches (one per recording)."""

    def __init__(self, recordings: Sequence[Recording], space: SearchSpace, base: Params):
        self.recordings = list(recordings)
        self.space = space
        self.base = base
        self.fs = recordings[0].sample_rate
        self.max_lag = max_lag(base.ear_distance_m, self.fs, base.c)
        self.weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
        self.caches: Dict[float, list] = {}  # frame size -> a LatticeCache per recording
        self.models: Dict[float, FrameModel] = {}  # frame size -> every method of the space
        self.tables: Dict[tuple, list] = {}  # (frame, step, voice, timing) -> per recording

    def n_framings(self) -> int:
        return len({key[:2] for key in self.tables})

    def fill(self, kws: List[dict], pool) -> None:
        """Compute the tables of the framings of ``kws`` not seen before."""
        for kw in kws:
            key = (kw["frame_s"], kw["step"], kw["voice"], kw["timing"])
            if key in self.tables:
                continue
            length, hop = frame_geometry(kw["frame_s"], kw["step"], self.fs)
            if length <= self.max_lag:
                self.tables[key] = []
                continue
            self._model(kw["frame_s"], kw["step"])  # before the threads share it
            self.tables[key] = list(pool.map(lambda i, kw=kw, n=length, h=hop: self._one(i, kw, n, h),
                                             range(len(self.recordings))))

    def _model(self, frame_s: float, step: float) -> FrameModel:
        if frame_s not in self.models:
            lattice = step_lattice(frame_s, list(self.space.grid("step")) + [step], self.fs)[2]
            geometry = FrameGeometry.of(frame_s, step, self.fs, self.max_lag,
                                        self.base.history_s)
            self.models[frame_s] = FrameModel(geometry, list(self.space.timing),
                                              list(self.space.voice), self.base)
            self.caches[frame_s] = [lattice_cache(r, r.audio.float(), geometry.frame_length,
                                                  lattice) for r in self.recordings]
        return self.models[frame_s]

    def _one(self, i: int, kw: dict, length: int, hop: int) -> Dict[str, torch.Tensor]:
        model = self._model(kw["frame_s"], kw["step"])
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
        """The objective of one trial from its framing's tables."""
        per_rec = self.tables[(kw["frame_s"], kw["step"], kw["voice"], kw["timing"])]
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
               study_name: str = "torchdoa", batch: int = 4, progress: bool = True,
               on_grid: bool = True) -> TPEResult:
    """TPE over Table 2 with optuna's ask/tell, ``batch`` trials asked together.

    ``on_grid``: frame and step on the grid's values; each framing's features (every
    voice and timing of the space) are computed once, by threads over the recordings,
    and sorted into :func:`sorted_tables`, so a trial that lands on a framing seen
    before costs two ``searchsorted`` per recording (the value is the one
    :class:`~torchdoa.pipeline.Pipeline` gives). Continuous frame and step evaluate
    each trial with the pipeline, the batch's trials side by side.

    The study lives in ``storage`` so it resumes after a crash and can be shared by
    several workers; ``n_trials`` counts the trials this call evaluates."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    t0 = time.perf_counter()
    sampler = optuna.samplers.TPESampler(seed=seed)
    study = optuna.create_study(study_name=study_name, storage=open_storage(storage, study_name),
                                sampler=sampler, direction="minimize", load_if_exists=True)
    grid = GridTables(recordings, space, base) if on_grid else None
    done = 0
    bar = tqdm(total=n_trials, desc=f"tpe: {objective}", unit="trial", disable=not progress)
    threads = torch.get_num_threads()
    # Recordings (grid) or trials (continuous) run side by side, one intra-op thread each.
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(threads) as pool:
            while done < n_trials:
                trials = [study.ask() for _ in range(min(batch, n_trials - done))]
                suggested = [suggest_params(trial, space, on_grid) for trial in trials]
                if grid is not None:
                    grid.fill(suggested, pool)
                    values = [grid.value(kw, objective, lam) for kw in suggested]
                else:
                    values = list(pool.map(lambda kw: evaluate_trial(
                        recordings, base, kw, objective, lam), suggested))
                for trial, value in zip(trials, values, strict=True):
                    study.tell(trial, value)
                done += len(trials)
                bar.update(len(trials))
                if grid is not None:
                    bar.set_postfix(framings=grid.n_framings())
    finally:
        torch.set_num_threads(threads)
        bar.close()
    finished = [t for t in study.trials if t.value is not None]
    best = min(finished, key=lambda t: t.value)
    p = best.params
    best_params = base.replace(voice=p["voice"], timing=p["timing"],
                               frame_s=round(p["frame_s"], 10), step=round(p["step"], 10),
                               low=best.user_attrs["low"], high=best.user_attrs["high"])
    return TPEResult(best_params, best.value, done, time.perf_counter() - t0, finished,
                     grid.n_framings() if grid is not None else 0)
