"""Parameter search over the paper's Table 2: the exhaustive grid and TPE (optuna).

Grid: the features that do not depend on a parameter are computed once. For a frame
size, every step size's frame starts lie on one lattice (hop ``g = gcd`` of the
hops), so the ITDs of every timing method and the ratios of every voice method are
computed once on the lattice frames and each step takes every ``m``-th of them
(previous-frame power onsets included). For all (low, high) pairs at once, each
recording's ratios are sorted once and the good, good-speech and squared-error
counts of ``low < r < high`` are differences of cumulative sums at two
``searchsorted`` positions; the scores are the same :mod:`torchdoa.metrics`
functions the single evaluation uses.
"""
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import reduce
from pathlib import Path
from statistics import NormalDist
from typing import Dict, List, Optional, Sequence

import torch
from tqdm.auto import tqdm

from ..core.features import feature_kernels, learned_ratio, multi_features
from ..core.pipeline import Pipeline
from ..functional.framing import frame_geometry, frame_signal, frame_times, history_frames, num_frames
from ..functional.head import azimuth_from_itd
from ..functional.itd import max_lag
from ..functional.metrics import OBJECTIVES, label_frames, scores, weighted_objectives
from ..functional.voice import HISTORY_VOICES, mono_mix, onset_ratio, srmr_spectral_kernels
from ..io.config import Params, SearchSpace
from ..io.dataset import Recording
from ..selectors.learned import RAW_FEATURES, load_selector
from ..selectors.silero import silero_ratio


@dataclass
class GridResult:
    """Per (voice, timing, frame, step): the best value and (low, high) of each objective."""

    space: SearchSpace
    voices: List[str]
    timings: List[str]
    frames: List[float]
    steps: List[float]
    pairs: torch.Tensor  # (P, 2) low, high
    best: Dict[str, torch.Tensor]  # objective -> (V, T, F, S) min over pairs
    best_pair: Dict[str, torch.Tensor]  # objective -> (V, T, F, S) argmin pair index
    mean_finite: Dict[str, torch.Tensor]  # objective -> (V, T, F, S) mean over finite pairs
    n_evaluated: int = 0
    wall_s: float = 0.0
    all_values: Optional[torch.Tensor] = None  # (V, T, F, S, P) of ``keep_all``

    def argbest(self, objective: str) -> Params:
        arr = self.best[objective]
        flat = int(torch.argmin(arr.flatten()))
        v, t, f, s = (int(i) for i in torch.unravel_index(torch.tensor(flat), arr.shape))
        low, high = self.pairs[int(self.best_pair[objective][v, t, f, s])].tolist()
        return Params(voice=self.voices[v], timing=self.timings[t], frame_s=self.frames[f],
                      step=self.steps[s], low=round(low, 10), high=round(high, 10))


def threshold_pairs(space: SearchSpace, dtype=torch.float64) -> torch.Tensor:
    """All (low, high) of the grid with ``low < high``: ``(P, 2)``."""
    lows = torch.tensor(space.grid("low"), dtype=torch.float64)
    highs = torch.tensor(space.grid("high"), dtype=torch.float64)
    lo, hi = torch.meshgrid(lows, highs, indexing="ij")
    keep = lo < hi
    return torch.stack([lo[keep], hi[keep]], 1).to(dtype)


def sorted_tables(ratio: torch.Tensor, speech: torch.Tensor,
                  sq_err: torch.Tensor) -> Dict[str, torch.Tensor]:
    """One framing's ratios sorted once, with cumulative speech and error sums: the
    tables :func:`counts_from_tables` reads any (low, high) from.

    Args:
        ratio: ``(frames,)``; speech: bool ``(frames,)``; sq_err: ``(T, frames)`` squared
            azimuth error (any value outside speech).

    Returns:
        ``ratio`` sorted ``(frames,)``, ``speech`` and ``sse`` cumulative sums
        ``(frames + 1,)`` and ``(T, frames + 1)`` (float64), ``n_speech`` scalar.
    """
    order = torch.argsort(ratio)
    sp = speech[order]
    cs = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(sp.double(), 0)])
    err = torch.where(sp, sq_err[:, order].double(), torch.zeros((), dtype=torch.float64))
    ce = torch.cat([torch.zeros(err.shape[0], 1, dtype=torch.float64), torch.cumsum(err, 1)], 1)
    return {"ratio": ratio[order].contiguous(), "speech": cs, "sse": ce,
            "n_speech": sp.sum().double()}


def counts_from_tables(tables: Dict[str, torch.Tensor], low: torch.Tensor,
                       high: torch.Tensor) -> Dict[str, torch.Tensor]:
    """Counts of ``low < ratio < high`` for every pair ``(P,)``: ``n_good`` and ``tp``
    ``(P,)``, ``sse`` ``(T, P)``, ``n_speech`` scalar."""
    sr = tables["ratio"]
    a = torch.searchsorted(sr, low.to(sr.dtype).contiguous(), right=True)  # r <= low
    b = torch.searchsorted(sr, high.to(sr.dtype).contiguous(), right=False)  # r < high
    b = torch.maximum(a, b)
    cs, ce = tables["speech"], tables["sse"]
    return {"n_good": (b - a).double(), "tp": cs[b] - cs[a], "sse": ce[:, b] - ce[:, a],
            "n_speech": tables["n_speech"]}


def pair_counts(ratio: torch.Tensor, speech: torch.Tensor, sq_err: torch.Tensor,
                low: torch.Tensor, high: torch.Tensor) -> Dict[str, torch.Tensor]:
    """Counts of ``low < ratio < high`` for every pair, from sorted cumulative sums.

    Args:
        ratio: ``(frames,)``; speech: bool ``(frames,)``; sq_err: ``(T, frames)``
            squared azimuth error (any value outside speech); low, high: ``(P,)`` in the
            ratio's dtype.

    Returns:
        ``n_good`` ``(P,)``, ``tp`` ``(P,)``, ``sse`` ``(T, P)``, ``n_speech`` scalar.
    """
    return counts_from_tables(sorted_tables(ratio, speech, sq_err), low, high)


@dataclass
class LatticeCache:
    """One recording's features on the lattice frames of one frame size, each lattice
    frame computed the first time a step needs it: a step's frames are every
    ``m``-th lattice frame, so the steps of a frame size share their work (the grid
    takes every lattice frame at once; TPE tries many steps per frame size, and 1000
    trials on kemar-dev need 2.2x fewer frames than framing by framing)."""

    rec: Recording
    lattice: int
    frames: torch.Tensor  # (n, 2, L), a view of the audio
    audio: torch.Tensor  # (2, time)
    history_length: int  # W, samples of the causal windows
    # (n, W) windows ending with each lattice frame and their SRMR kernels, built the
    # first time a causal voice needs them
    history: Optional[torch.Tensor]
    history_kernels: Optional[torch.Tensor]
    values: Dict[str, torch.Tensor]  # "tau:<timing>", "score:<voice>", "raw" -> (n, ...)
    done: Dict[str, torch.Tensor]  # same keys -> bool (n,)


def lattice_cache(rec: Recording, audio: torch.Tensor, length: int, lattice: int,
                  history_length: int = 0) -> LatticeCache:
    """An empty :class:`LatticeCache` for frames of ``length`` on hop ``lattice``."""
    return LatticeCache(rec, lattice, frame_signal(audio, length, lattice), audio,
                        max(length, history_length), None, None, {}, {})


def lattice_take(cache: LatticeCache, idx: torch.Tensor, timings: List[str],
                 voices: List[str], max_lag_: int, basis: torch.Tensor,
                 kernels: torch.Tensor, chunk: int = 0):
    """The lattice features at positions ``idx`` (``(k,)``), computing those missing
    by :func:`~torchdoa.features.multi_features`, ``chunk`` frames at a time (0: about
    4e6 samples per channel, which bounds the gathered copy).

    Returns ``(T, k)`` ITD, ``(V, k)`` scores (``onsets=False``: frame powers for
    ``po`` and ``learned``) and ``(k, 13)`` raw features of the learned selector.
    """
    n = cache.frames.size(0)
    if idx.numel() == 0:  # a recording shorter than one frame
        empty = cache.frames.new_zeros(0)
        return (empty.new_zeros(len(timings), 0), empty.new_zeros(len(voices), 0),
                empty.new_zeros(0, len(RAW_FEATURES)) if "learned" in voices else empty)
    keys = ["tau:" + t for t in timings] + ["score:" + v for v in voices]
    if "learned" in voices:
        keys.append("raw")
    missing = torch.zeros(idx.numel(), dtype=torch.bool)
    for key in keys:
        if key not in cache.done:
            cache.done[key] = torch.zeros(n, dtype=torch.bool)
        missing |= ~cache.done[key][idx]
    todo = idx[missing]
    need_t = [t for t in timings if not bool(cache.done["tau:" + t][todo].all())]
    need_v = [v for v in voices if not bool(cache.done["score:" + v][todo].all())]
    history = any(v in HISTORY_VOICES for v in need_v)
    if history and cache.history is None:
        w = cache.history_length
        # The windows of every step's frames end where the lattice frames end.
        cache.history = history_frames(mono_mix(cache.audio), cache.frames.size(-1),
                                       cache.lattice, w)
        cache.history_kernels = srmr_spectral_kernels(w, cache.rec.sample_rate,
                                                      cache.audio.dtype)
    chunk = chunk or max(1, (1 << 22) // cache.frames.size(-1))
    for start in range(0, todo.numel(), chunk):
        pos = todo[start:start + chunk]
        tau, score, raw = multi_features(
            cache.frames[pos], cache.rec.sample_rate, max_lag_, need_t, need_v, basis,
            kernels, onsets=False, history=cache.history[pos] if history else None,
            history_kernels=cache.history_kernels if history else None)
        rows = [("tau:" + t, tau[j]) for j, t in enumerate(need_t)]
        rows += [("score:" + v, score[j]) for j, v in enumerate(need_v)]
        if "learned" in need_v:
            rows.append(("raw", raw))
        for key, value in rows:
            if key not in cache.values:
                cache.values[key] = value.new_zeros((n,) + tuple(value.shape[1:]))
            cache.values[key][pos] = value
            cache.done[key][pos] = True
    tau = torch.stack([cache.values["tau:" + t][idx] for t in timings])
    score = torch.stack([cache.values["score:" + v][idx] for v in voices])
    raw = cache.values["raw"][idx] if "learned" in voices else score.new_empty(0)
    return tau, score, raw


def step_lattice(frame_s: float, steps: Sequence[float], sample_rate: int):
    """Frame length, every step's hop and their lattice (the hops' gcd) for one frame
    size: ``(L, [hop], lattice)``."""
    geo = [frame_geometry(frame_s, s, sample_rate) for s in steps]
    hops = [h for _, h in geo]
    return geo[0][0], hops, reduce(math.gcd, hops)


def step_ratio(rec: Recording, voice: str, score: torch.Tensor, raw: torch.Tensor, m: int,
               length: int, hop: int, selector: Optional[List[torch.Tensor]] = None
               ) -> torch.Tensor:
    """The ratio of one voice for the step taking every ``m``-th lattice frame (hop
    ``hop``), from its lattice ``score`` row: ``(lattice frames,) -> (frames,)``."""
    # po: the previous frame of the step's own framing
    if voice == "po":
        return onset_ratio(score[::m])
    if voice == "learned":
        return learned_ratio(raw[::m], onset_ratio(score[::m]), selector)
    if voice == "silero":
        return silero_ratio(rec.audio, rec.sample_rate, length, hop).to(score.dtype)
    return score[::m]


def step_errors(rec: Recording, tau: torch.Tensor, length: int, hop: int,
                ear_distance_m: float, c: float, head: str):
    """Speech flags and squared azimuth errors of one step's frames.

    ``tau``: ``(T, frames)``. Returns bool ``(frames,)`` and float64 ``(T, frames)``.
    """
    lab = rec.labels
    times = frame_times(tau.shape[-1], length, hop, rec.sample_rate)
    speech, truth = label_frames(times, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                                 lab.azimuth_end_deg)
    sq = (azimuth_from_itd(tau, ear_distance_m, c, head).double() - truth).square()
    return speech, sq


def recording_tables(rec: Recording, audio: torch.Tensor, length: int, lattice: int,
                     hops: Sequence[int], max_lag_: int, timings: List[str], voices: List[str],
                     basis: torch.Tensor, kernels: torch.Tensor, ear_distance_m: float,
                     c: float, head: str, history_length: int = 0,
                     selector: Optional[List[torch.Tensor]] = None
                     ) -> List[List[Dict[str, torch.Tensor]]]:
    """One recording's :func:`sorted_tables` for every step of one frame size and
    every voice (``[step][voice]``), the features computed once on the lattice.

    ``history_length``: samples of the causal selectors' window (``W >= L``);
    ``selector``: the learned selector's weights.
    """
    cache = lattice_cache(rec, audio, length, lattice, history_length)
    tau_all, score_all, raw_all = lattice_take(cache, torch.arange(cache.frames.size(0)),
                                               timings, voices, max_lag_, basis, kernels)
    out = []
    for hop in hops:
        m = hop // lattice
        speech, sq = step_errors(rec, tau_all[:, ::m], length, hop, ear_distance_m, c, head)
        out.append([sorted_tables(step_ratio(rec, voice, score_all[vi], raw_all, m, length,
                                             hop, selector), speech, sq)
                    for vi, voice in enumerate(voices)])
    return out


def recording_counts(rec: Recording, audio: torch.Tensor, length: int, lattice: int,
                     hops: Sequence[int], max_lag_: int, timings: List[str], voices: List[str],
                     basis: torch.Tensor, kernels: torch.Tensor, low: torch.Tensor,
                     high: torch.Tensor, ear_distance_m: float, c: float,
                     head: str, history_length: int = 0,
                     selector: Optional[List[torch.Tensor]] = None) -> Dict[str, torch.Tensor]:
    """One recording's counts for every step of one frame size and every (low, high).

    Returns:
        ``n_good`` and ``tp`` ``(V, S, P)``, ``sse`` ``(V, T, S, P)``, ``n_speech`` ``(S,)``.
    """
    tables = recording_tables(rec, audio, length, lattice, hops, max_lag_, timings, voices,
                              basis, kernels, ear_distance_m, c, head, history_length, selector)
    V, T, S, P = len(voices), len(timings), len(hops), low.numel()
    out = {"n_good": torch.zeros(V, S, P, dtype=torch.float64),
           "tp": torch.zeros(V, S, P, dtype=torch.float64),
           "sse": torch.zeros(V, T, S, P, dtype=torch.float64),
           "n_speech": torch.zeros(S, dtype=torch.float64)}
    for si in range(S):
        for vi in range(V):
            cnt = counts_from_tables(tables[si][vi], low, high)
            out["n_good"][vi, si] = cnt["n_good"]
            out["tp"][vi, si] = cnt["tp"]
            out["sse"][vi, :, si] = cnt["sse"]
            out["n_speech"][si] = cnt["n_speech"]
    return out


def grid_search(recordings: Sequence[Recording], space: SearchSpace = SearchSpace(),
                ear_distance_m: float = 0.18, c: float = 343.0, lam: float = 0.5,
                head: str = "woodworth", dtype: torch.dtype = torch.float32,
                progress: bool = True, keep_all: Optional[str] = None,
                workers: Optional[int] = None, history_s: float = 0.5,
                selector_model: str = "") -> GridResult:
    """Every combination of the grid, none sampled or skipped.

    ``history_s`` and ``selector_model`` are those of :class:`torchdoa.config.Params`,
    for the voices ``srmr_causal`` and ``learned``.

    Recordings are processed by ``workers`` threads (default: torch's thread count),
    each with one intra-op thread: the per-block ops are too small to share well
    between threads, whole recordings are not. ``keep_all`` names an objective whose
    value for every combination is kept in ``all_values`` (``(V, T, F, S, P)``; for
    small grids and tests). Long runs should flush denormals first
    (``torch.set_flush_denormal(True)``, as the command line does): near-silent frames
    otherwise slow the FFT work several-fold.
    """
    if not recordings:
        raise ValueError("no recordings to search on (is the split empty?)")
    t0 = time.perf_counter()
    fs = recordings[0].sample_rate
    voices, timings = list(space.voice), list(space.timing)
    frames_s, steps = space.grid("frame_s"), space.grid("step")
    pairs = threshold_pairs(space)
    low, high = pairs[:, 0].to(dtype).contiguous(), pairs[:, 1].to(dtype).contiguous()
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    K = max_lag(ear_distance_m, fs, c)
    shape = (len(voices), len(timings), len(frames_s), len(steps))
    best = {o: torch.full(shape, math.inf, dtype=torch.float64) for o in OBJECTIVES}
    best_pair = {o: torch.zeros(shape, dtype=torch.long) for o in OBJECTIVES}
    mean_finite = {o: torch.full(shape, math.nan, dtype=torch.float64) for o in OBJECTIVES}
    audio = [r.audio.to(dtype) for r in recordings]
    selector = None
    if "learned" in voices:
        selector = [w.detach().to(dtype) for w in load_selector(selector_model).weight_list()]
    history_length = int(round(history_s * fs))
    all_values = (torch.full(shape + (len(pairs),), math.inf, dtype=torch.float64)
                  if keep_all else None)
    bar = tqdm(total=len(frames_s) * len(recordings), desc="grid: features", unit="rec",
               disable=not progress)
    n_eval = 0
    threads = torch.get_num_threads()
    workers = workers or threads
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(workers) as pool:
            for fi, frame_s in enumerate(frames_s):
                L, hops, lattice = step_lattice(frame_s, steps, fs)
                if L <= K:
                    bar.update(len(recordings))
                    continue
                basis, kern = feature_kernels(L, fs, K, dtype)

                def counts(i, L=L, hops=hops, lattice=lattice, basis=basis, kern=kern):
                    out = recording_counts(recordings[i], audio[i], L, lattice, hops, K, timings,
                                           voices, basis, kern, low, high, ear_distance_m, c,
                                           head, history_length, selector)
                    bar.update(1)
                    return out

                per_rec = list(pool.map(counts, range(len(recordings))))
                # (V, R, S, P), (V, T, R, S, P), (R, S)
                n_good = torch.stack([r["n_good"] for r in per_rec], 1)
                tp = torch.stack([r["tp"] for r in per_rec], 1)
                sse = torch.stack([r["sse"] for r in per_rec], 2)
                n_speech = torch.stack([r["n_speech"] for r in per_rec], 0)
                for si in range(len(steps)):
                    for vi in range(len(voices)):
                        for ti in range(len(timings)):
                            s = scores(n_good[vi, :, si].T, n_speech[:, si], tp[vi, :, si].T,
                                       sse[vi, ti, :, si].T)  # (P, R)
                            obj = weighted_objectives(s["f1"], s["mse"], s["failed"], weights,
                                                      frame_s, lam)
                            if all_values is not None:
                                all_values[vi, ti, fi, si] = obj[keep_all]
                            for o in OBJECTIVES:
                                v = obj[o]
                                j = int(torch.argmin(v))
                                best[o][vi, ti, fi, si] = v[j]
                                best_pair[o][vi, ti, fi, si] = j
                                fin = torch.isfinite(v)
                                if bool(fin.any()):
                                    mean_finite[o][vi, ti, fi, si] = v[fin].mean()
                            n_eval += len(pairs)
    finally:
        torch.set_num_threads(threads)
        bar.close()
    return GridResult(space, voices, timings, frames_s, steps, pairs, best, best_pair,
                      mean_finite, n_eval, time.perf_counter() - t0, all_values)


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
    fs = recordings[0].sample_rate
    voices = list(space.voice)
    K = max_lag(base.ear_distance_m, fs, base.c)
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    selector = None
    if on_grid and "learned" in voices:
        selector = [w.detach() for w in load_selector(base.selector_model).weight_list()]
    # Per frame size and recording, a LatticeCache of the features on the lattice of
    # every step of the space (the grid's lattice), filled as trials need frames; per
    # (framing, voice, timing), the sorted tables of counts_from_tables.
    caches: Dict[float, list] = {}
    tables: Dict[tuple, list] = {}
    history_length = int(round(base.history_s * fs))

    def evaluate(kw: dict) -> float:
        if not 0 < kw["low"] < kw["high"]:
            return math.inf
        try:
            return Pipeline(base.replace(**kw), fs).evaluate(recordings, lam).objectives[objective]
        except ValueError:
            return math.inf

    def fill(kws: List[dict], pool) -> None:
        for kw in kws:
            frame_s, step = kw["frame_s"], kw["step"]
            pair = (frame_s, step, kw["voice"], kw["timing"])
            if pair in tables:
                continue
            length, hop = frame_geometry(frame_s, step, fs)
            if length <= K:
                tables[pair] = []
                continue
            if frame_s not in caches:
                lattice = step_lattice(frame_s, list(space.grid("step")) + [step], fs)[2]
                caches[frame_s] = [lattice_cache(r, r.audio.float(), length, lattice,
                                                 history_length) for r in recordings]
            basis, kern = feature_kernels(length, fs, K)

            def one(i, kw=kw, length=length, hop=hop, basis=basis, kern=kern):
                rec, cache = recordings[i], caches[kw["frame_s"]][i]
                if hop % cache.lattice:
                    raise ValueError(f"step {kw['step']} is off the lattice of "
                                     f"{cache.lattice} samples")
                m = hop // cache.lattice
                idx = torch.arange(num_frames(rec.audio.size(-1), length, hop)) * m
                tau, score, raw = lattice_take(cache, idx, [kw["timing"]], [kw["voice"]], K,
                                               basis, kern)
                ratio = step_ratio(rec, kw["voice"], score[0], raw, 1, length, hop, selector)
                speech, sq = step_errors(rec, tau, length, hop, base.ear_distance_m, base.c,
                                         base.head)
                return sorted_tables(ratio, speech, sq)

            tables[pair] = list(pool.map(one, range(len(recordings))))

    def n_framings() -> int:
        return len({pair[:2] for pair in tables})

    def value_on_grid(kw: dict) -> float:
        per_rec = tables[(kw["frame_s"], kw["step"], kw["voice"], kw["timing"])]
        if not per_rec or not 0 < kw["low"] < kw["high"]:
            return math.inf
        low = torch.tensor([kw["low"]])
        high = torch.tensor([kw["high"]])
        f1, mse, failed = [], [], []
        for tabs in per_rec:
            cnt = counts_from_tables(tabs, low, high)
            sc = scores(cnt["n_good"], cnt["n_speech"], cnt["tp"], cnt["sse"][0])
            f1.append(sc["f1"])
            mse.append(sc["mse"])
            failed.append(sc["failed"])
        obj = weighted_objectives(torch.cat(f1), torch.cat(mse), torch.cat(failed), weights,
                                  kw["frame_s"], lam)
        return float(obj[objective])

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
                if on_grid:
                    fill(suggested, pool)
                    values = [value_on_grid(kw) for kw in suggested]
                else:
                    values = list(pool.map(evaluate, suggested))
                for trial, value in zip(trials, values, strict=True):
                    study.tell(trial, value)
                done += len(trials)
                bar.update(len(trials))
                bar.set_postfix(framings=n_framings())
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
                     n_framings())
