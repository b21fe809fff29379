"""The exhaustive grid over the paper's Table 2: every combination, none sampled.

The features that do not depend on a parameter are computed once: per frame size on
the lattice of every step (:mod:`torchdoa.tuning.lattice`), and for all (low, high)
pairs at once by the count algebra of :mod:`torchdoa.functional.counts`; the scores
are :func:`torchdoa.functional.metrics.objectives_from_counts`, as for the single
evaluation.
"""
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Dict, List, Optional, Sequence

import torch
from tqdm.auto import tqdm

from ..core.frame_model import FrameModel
from ..functional.counts import counts_from_tables, sorted_tables
from ..functional.framing import FrameGeometry, frame_times, num_frames
from ..functional.head import azimuth_from_itd
from ..functional.itd import max_lag
from ..functional.metrics import OBJECTIVES, frontal_azimuth, objectives_from_counts
from ..io.config import Params, SearchSpace
from ..io.dataset import Recording
from .lattice import lattice_cache, lattice_step, step_lattice, step_ratio
from .validation import (
    cross_validate,
    floor_f1,
    framing_mean,
    held_out_spread,
    nested_scores,
    one_se_choice,
    one_se_summary,
    pair_neighbours,
    pick_pairs,
    quantile_rule,
    within_one_se,
)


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
    base: Params = Params()
    # With ``folds``: objective -> (V, T, F, S) held-out value (thresholds fitted for
    # that objective on the training folds), and the (V, T, F, S, folds) pairs fitted.
    folds: Optional[List[List[int]]] = None
    held_out: Optional[Dict[str, torch.Tensor]] = None
    held_out_pair: Optional[Dict[str, torch.Tensor]] = None
    # With ``nested``: objective -> (V, T, F, S, folds) inner values, and -> the
    # (V, T, F, S, R) counts of each recording at its outer fold's thresholds.
    inner: Optional[Dict[str, torch.Tensor]] = None
    outer_counts: Optional[Dict[str, Dict[str, torch.Tensor]]] = None
    weights: Optional[torch.Tensor] = None  # (R,) sigma of the recordings
    # The cross-validated rankings (held-out and nested) by the mean over the frame sizes
    # and steps within this many grid steps (validation.framing_mean; 0: each its own).
    smooth_framing: int = 0
    # With a fallback recall floor (with_fallback): objective -> the (V, T, F, S, folds)
    # thresholds each outer fold of the nested estimate fitted (held_out_pair otherwise),
    # and objective -> the recall floor the ranking used ("ranking") and each outer fold's
    # search used ("nested", per fold).
    nested_pair: Optional[Dict[str, torch.Tensor]] = None
    recall_floors: Optional[Dict[str, dict]] = None
    # With folds: objective -> the (V, T, F, S) held-out values' standard error over the
    # held-out recordings and their held-out F1; with nested, -> the same (V, T, F, S,
    # folds) of the inner values. ``one_se``: the cross-validated rankings, held out and
    # nested, by the one-standard-error rule (validation.one_se_choice), not the argmin.
    held_out_se: Optional[Dict[str, torch.Tensor]] = None
    held_out_f1: Optional[Dict[str, torch.Tensor]] = None
    inner_se: Optional[Dict[str, torch.Tensor]] = None
    inner_f1: Optional[Dict[str, torch.Tensor]] = None
    one_se: bool = False

    def nested(self, objective: str, lam: float = 0.5) -> Dict[str, torch.Tensor]:
        """Nested cross-validation of the whole search for ``objective``: each outer
        fold's configuration is the one its inner cross-validation (on that fold's
        training recordings) ranks first, its thresholds fitted on those recordings;
        the fold's held-out recordings are scored with both.

        Returns the objectives over the held-out recordings (``joint_reg`` with the
        sigma-weighted mean of the chosen frame sizes), their ``counts``, ``choice``
        ``(folds, 4)`` (each fold's ``v, t, f, s``), ``pairs`` ``(folds,)``,
        ``recordings`` and ``failed_folds``: the outer folds whose inner search found no
        configuration with an admissible pair (every inner value ``+inf``: the F1 or
        recall floor out of reach on every configuration); with any, the objectives are
        ``+inf``, as a configuration's are where a fold admits no pair.
        """
        from .validation import nested_choice

        shape = self.inner[objective].shape[:-1]
        inner = framing_mean(self.inner[objective], self.smooth_framing).reshape(-1, len(self.folds))
        outer = {k: v.reshape(-1, v.size(-1)) for k, v in self.outer_counts[objective].items()}
        pick = None
        if self.one_se:
            pick = one_se_choice(inner, self.inner_se[objective].reshape(-1, len(self.folds)),
                                 self.inner_f1[objective].reshape(-1, len(self.folds)))
        held = nested_choice(inner, outer, self.folds, pick)
        # A fold whose inner search admits no configuration has no choice (argmin's
        # first index is no choice): the procedure fails there.
        failed = [f for f, ok in enumerate(self.folds_admitting(objective).tolist()) if not ok]
        choice = torch.stack(torch.unravel_index(held["choice"], shape), -1)
        owner = {i: f for f, members in enumerate(self.folds) for i in members}
        recs = held["recordings"].tolist()
        w = self.weights[held["recordings"]]
        frame = torch.tensor([self.frames[int(choice[owner[i], 2])] for i in recs],
                             dtype=torch.float64)
        res = objectives_from_counts(held["n_good"], held["n_speech"], held["tp"], held["sse"],
                                     w, float((w * frame).sum() / w.sum()), lam)
        fold_pair = (self.nested_pair or self.held_out_pair)[objective]
        pairs = torch.stack([fold_pair[tuple(c.tolist()) + (f,)] for f, c in enumerate(choice)])
        if failed:
            for o in OBJECTIVES:
                res[o] = torch.full_like(res[o], math.inf)
        res.update(counts=held, choice=choice, pairs=pairs, recordings=held["recordings"],
                   failed_folds=failed)
        return res

    def folds_admitting(self, objective: str) -> torch.Tensor:
        """``(folds,)`` bool: whether each nested outer fold's inner search admits some
        configuration (a finite value of what :meth:`nested` ranks by)."""
        inner = framing_mean(self.inner[objective], self.smooth_framing)
        return torch.isfinite(inner.reshape(-1, len(self.folds))).any(0)

    def _ranking(self, objective: str, held_out: bool) -> torch.Tensor:
        """The ``(V, T, F, S)`` values the configurations are ranked by: with
        ``held_out``, ``+inf`` where the thresholds cannot be fitted on every recording
        (the winner's are refitted there, :meth:`argbest`)."""
        if not held_out:
            return self.best[objective]
        ranked = framing_mean(self.held_out[objective], self.smooth_framing)
        return torch.where(torch.isfinite(self.best[objective]), ranked, torch.full_like(ranked, math.inf))

    def has_best(self, objective: str, held_out: bool = False) -> bool:
        """Whether some configuration has a finite value to rank by (:meth:`best_index`)."""
        return bool(torch.isfinite(self._ranking(objective, held_out)).any())

    def best_index(self, objective: str, held_out: bool = False) -> tuple:
        """``(v, t, f, s)`` of the best configuration: by the in-sample value, or by
        the cross-validated one (``held_out``; its framing mean with ``smooth_framing``;
        with ``one_se``, :func:`~torchdoa.tuning.validation.one_se_choice` of it).
        Raises ``ValueError`` where no configuration has a finite value (there is no
        best to name)."""
        arr = self._ranking(objective, held_out)
        if not bool(torch.isfinite(arr).any()):
            raise ValueError(
                f"no configuration of the grid has an admissible threshold pair for {objective}"
                + (" in every fold" if held_out else "") + ": every value is +inf (the F1 or recall "
                "floor, --min-f1 or --min-recall, is out of reach, or a recording has no good "
                "speech frame at any pair); lower the floor or widen the space")
        if held_out and self.one_se:
            return self._one_se_index(objective)
        flat = int(torch.argmin(arr.flatten()))
        return tuple(int(i) for i in torch.unravel_index(torch.tensor(flat), arr.shape))

    def _one_se_index(self, objective: str) -> tuple:
        """``(v, t, f, s)`` the one-standard-error rule takes in the held-out ranking."""
        arr = self._ranking(objective, True)
        flat = one_se_choice(arr.flatten(), self.held_out_se[objective].flatten(),
                             self.held_out_f1[objective].flatten())
        return tuple(int(i) for i in torch.unravel_index(flat, arr.shape))

    def best_held_out_index(self, objective: str) -> tuple:
        """``(v, t, f, s)`` of the best cross-validated value (``--rank best``'s choice,
        whatever the rule)."""
        arr = self._ranking(objective, True)
        return tuple(int(i) for i in torch.unravel_index(torch.argmin(arr.flatten()), arr.shape))

    def within_one_se(self, objective: str) -> List[tuple]:
        """``(v, t, f, s)`` of every configuration whose held-out ranking value is within
        one standard error of the best's: those the one-standard-error rule chooses among."""
        arr = self._ranking(objective, True)
        near = within_one_se(arr.flatten(), self.held_out_se[objective].flatten()).reshape(arr.shape)
        return [tuple(int(i) for i in row) for row in torch.nonzero(near)]

    def one_se_summary(self, objective: str) -> Dict[str, float]:
        """What the one-standard-error rule saw in the held-out ranking: the best value,
        its standard error, how many configurations lie within it (``within``) and the
        value and held-out F1 of the one it takes."""
        return one_se_summary(self._ranking(objective, True).flatten(),
                              self.held_out_se[objective].flatten(),
                              self.held_out_f1[objective].flatten())

    def params_at(self, objective: str, index: tuple, pair: Optional[int] = None) -> Params:
        """The configuration at ``index`` with its in-sample best pair for ``objective``
        (all recordings; or the pair index ``pair``)."""
        v, t, f, s = index
        j = int(self.best_pair[objective][v, t, f, s]) if pair is None else int(pair)
        low, high = self.pairs[j].tolist()
        return self.base.replace(voice=self.voices[v], timing=self.timings[t],
                                 frame_s=self.frames[f], step=self.steps[s],
                                 low=round(low, 10), high=round(high, 10))

    def argbest(self, objective: str, held_out: bool = False) -> Params:
        """The best configuration for ``objective`` and its thresholds fitted on every
        recording; ``held_out`` ranks the configurations by their cross-validated
        value (the thresholds of the winner are then refitted on all recordings)."""
        return self.params_at(objective, self.best_index(objective, held_out))


def with_fallback(primary: GridResult, fallback: GridResult, floors: Sequence[float]) -> GridResult:
    """One search's results under a recall floor and a lower fallback one (``floors``:
    the two values): for each objective, the ranking (in-sample, or held out with folds)
    is the primary's where some configuration is admissible under it, else the
    fallback's; and each outer fold of the nested estimate searches under the primary
    floor where its training recordings admit a configuration under it, else under the
    fallback. Both are the same grid, scored from the same counts
    (:func:`grid_search`'s ``fallback_recall``)."""
    held = primary.folds is not None
    out = {k: {} for k in ("best", "best_pair", "mean_finite", "held_out", "held_out_pair",
                           "held_out_se", "held_out_f1")}
    inner = {} if primary.inner is not None else None
    outer = {} if primary.outer_counts is not None else None
    nested_pair = {} if primary.inner is not None else None
    inner_se = {} if primary.inner is not None else None
    inner_f1 = {} if primary.inner is not None else None
    used: Dict[str, dict] = {}
    for o in OBJECTIVES:
        top = primary if primary.has_best(o, held) else fallback
        for k in out:
            if getattr(top, k) is not None:
                out[k][o] = getattr(top, k)[o]
        used[o] = {"ranking": floors[0] if top is primary else floors[1]}
        if inner is None:
            continue
        inner[o] = primary.inner[o].clone()
        inner_se[o] = primary.inner_se[o].clone()
        inner_f1[o] = primary.inner_f1[o].clone()
        outer[o] = {k: v.clone() for k, v in primary.outer_counts[o].items()}
        nested_pair[o] = primary.held_out_pair[o].clone()
        admits = primary.folds_admitting(o).tolist()
        fold_floors = []
        for f, members in enumerate(primary.folds):
            if admits[f]:
                fold_floors.append(floors[0])
                continue
            fold_floors.append(floors[1])
            inner[o][..., f] = fallback.inner[o][..., f]
            inner_se[o][..., f] = fallback.inner_se[o][..., f]
            inner_f1[o][..., f] = fallback.inner_f1[o][..., f]
            nested_pair[o][..., f] = fallback.held_out_pair[o][..., f]
            for k in outer[o]:
                outer[o][k][..., members] = fallback.outer_counts[o][k][..., members]
        used[o]["nested"] = fold_floors
    return replace(primary, best=out["best"], best_pair=out["best_pair"], mean_finite=out["mean_finite"],
                   held_out=out["held_out"] or None, held_out_pair=out["held_out_pair"] or None,
                   held_out_se=out["held_out_se"] or None, held_out_f1=out["held_out_f1"] or None,
                   inner=inner, inner_se=inner_se, inner_f1=inner_f1, outer_counts=outer,
                   nested_pair=nested_pair, recall_floors=used)


def threshold_pairs(space: SearchSpace, dtype=torch.float64) -> torch.Tensor:
    """All (low, high) of the grid with ``low < high``: ``(P, 2)``."""
    lows = torch.tensor(space.grid("low"), dtype=torch.float64)
    highs = torch.tensor(space.grid("high"), dtype=torch.float64)
    lo, hi = torch.meshgrid(lows, highs, indexing="ij")
    keep = lo < hi
    return torch.stack([lo[keep], hi[keep]], 1).to(dtype)

def step_errors(rec: Recording, tau: torch.Tensor, length: int, hop: int, base: Params):
    """Speech flags and squared azimuth errors of one step's frames.

    ``tau``: ``(T, frames)``. Returns bool ``(frames,)`` and float64 ``(T, frames)``.
    """
    times = frame_times(tau.shape[-1], length, hop, rec.sample_rate)
    speech, truth = rec.labels.frames(times)
    # a talker behind the head is scored at its frontal mirror, as evaluate scores it
    sq = (azimuth_from_itd(tau, base.ear_distance_m, base.c, base.head).double()
          - frontal_azimuth(truth)).square()
    return speech, sq


def recording_tables(rec: Recording, audio: torch.Tensor, model: FrameModel, lattice: int,
                     hops: Sequence[int], base: Params) -> List[List[Dict[str, torch.Tensor]]]:
    """One recording's :func:`sorted_tables` for every step of one frame size and
    every voice of the ``model`` (``[step][voice]``), the features computed once on
    the lattice."""
    length = model.frame_length
    cache = lattice_cache(rec, audio, length, lattice)
    out = []
    for hop in hops:
        m = hop // lattice
        n = num_frames(audio.size(-1), length, hop)
        tau, rows = lattice_step(cache, m, n, model, model.timing_names, model.voice_names)
        speech, sq = step_errors(rec, tau, length, hop, base)
        out.append([sorted_tables(step_ratio(cache, model, v, rows[vi], hop), speech, sq)
                    for vi, v in enumerate(model.voice_names)])
    return out


def recording_counts(rec: Recording, audio: torch.Tensor, model: FrameModel, lattice: int,
                     hops: Sequence[int], low: torch.Tensor, high: torch.Tensor,
                     base: Params) -> Dict[str, torch.Tensor]:
    """One recording's counts for every step of one frame size and every (low, high).

    Returns:
        ``n_good`` and ``tp`` ``(V, S, P)``, ``sse`` ``(V, T, S, P)``, ``n_speech`` ``(S,)``.
    """
    tables = recording_tables(rec, audio, model, lattice, hops, base)
    V, T = len(model.voice_names), len(model.timing_names)
    S, P = len(hops), low.numel()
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


class GridTable:
    """The grid's running results, ``(V, T, F, S)`` per objective: best over the
    (low, high) pairs, its pair, the mean over finite pairs, and optionally every
    pair's value of ``keep_all`` (``(V, T, F, S, P)``)."""

    def __init__(self, shape, n_pairs: int, keep_all: Optional[str] = None,
                 folds: Optional[List[List[int]]] = None, nested: bool = False,
                 n_recordings: int = 0, min_f1: float = 0.0, min_recall: float = 0.0,
                 neighbours: Optional[torch.Tensor] = None,
                 quantiles: Optional[Dict[str, torch.Tensor]] = None, extra: int = 0):
        self.extra = extra
        self.best = {o: torch.full(shape, math.inf, dtype=torch.float64) for o in OBJECTIVES}
        self.best_pair = {o: torch.zeros(shape, dtype=torch.long) for o in OBJECTIVES}
        self.mean_finite = {o: torch.full(shape, math.nan, dtype=torch.float64)
                            for o in OBJECTIVES}
        self.keep_all = keep_all
        self.all_values = (torch.full(tuple(shape) + (n_pairs,), math.inf, dtype=torch.float64)
                           if keep_all else None)
        self.folds = folds
        self.min_f1 = float(min_f1)
        self.min_recall = float(min_recall)
        self.neighbours = neighbours
        self.quantiles = quantiles
        self.held_out = ({o: torch.full(shape, math.inf, dtype=torch.float64) for o in OBJECTIVES}
                         if folds else None)
        self.held_out_pair = ({o: torch.zeros(tuple(shape) + (len(folds),), dtype=torch.long)
                               for o in OBJECTIVES} if folds else None)
        self.held_out_se = ({o: torch.full(shape, math.inf, dtype=torch.float64) for o in OBJECTIVES}
                            if folds else None)
        self.held_out_f1 = ({o: torch.zeros(shape, dtype=torch.float64) for o in OBJECTIVES}
                            if folds else None)
        self.inner = self.outer_counts = self.inner_se = self.inner_f1 = None
        if nested:
            if not folds:
                raise ValueError("nested cross-validation needs folds (--validate)")
            self.inner = {o: torch.full(tuple(shape) + (len(folds),), math.inf,
                                        dtype=torch.float64) for o in OBJECTIVES}
            self.inner_se = {o: torch.full(tuple(shape) + (len(folds),), math.inf,
                                           dtype=torch.float64) for o in OBJECTIVES}
            self.inner_f1 = {o: torch.zeros(tuple(shape) + (len(folds),), dtype=torch.float64)
                             for o in OBJECTIVES}
            self.outer_counts = {o: {k: torch.zeros(tuple(shape) + (n_recordings,),
                                                    dtype=torch.float64)
                                     for k in ("n_good", "tp", "sse", "n_speech")}
                                 for o in OBJECTIVES}

    def add(self, fi: int, per_rec: List[Dict[str, torch.Tensor]], weights: torch.Tensor,
            frame_s: float, lam: float) -> int:
        """Score frame size ``fi`` from each recording's :func:`recording_counts`;
        returns the number of combinations scored."""
        # (V, R, S, P), (V, T, R, S, P), (R, S)
        n_good = torch.stack([r["n_good"] for r in per_rec], 1)
        tp = torch.stack([r["tp"] for r in per_rec], 1)
        sse = torch.stack([r["sse"] for r in per_rec], 2)
        n_speech = torch.stack([r["n_speech"] for r in per_rec], 0)
        V, T, _, S, P = sse.shape
        for si in range(S):
            for vi in range(V):
                for ti in range(T):
                    obj = floor_f1(objectives_from_counts(  # (P, R) counts -> (P,)
                        n_good[vi, :, si].T, n_speech[:, si], tp[vi, :, si].T,
                        sse[vi, ti, :, si].T, weights, frame_s, lam), self.min_f1, self.min_recall,
                        weights, self.quantiles)
                    at = (vi, ti, fi, si)
                    if self.all_values is not None:
                        self.all_values[at] = obj[self.keep_all]
                    for o in OBJECTIVES:
                        v = obj[o]
                        j, value = pick_pairs(v, self.neighbours)
                        self.best[o][at] = value
                        self.best_pair[o][at] = j
                        fin = torch.isfinite(v)
                        if bool(fin.any()):
                            self.mean_finite[o][at] = v[fin].mean()
                    if self.folds:
                        self._validate(at, {"n_good": n_good[vi, :, si].T,
                                            "n_speech": n_speech[:, si], "tp": tp[vi, :, si].T,
                                            "sse": sse[vi, ti, :, si].T}, weights, frame_s, lam)
        return V * T * S * P

    def _validate(self, at: tuple, counts: Dict[str, torch.Tensor], weights: torch.Tensor,
                  frame_s: float, lam: float) -> None:
        """Cross-validate one configuration from its ``(P, R)`` counts (and the inner
        loop of nested cross-validation)."""
        cv = cross_validate(counts, weights, frame_s, lam, self.folds, self.min_f1, self.min_recall,
                            self.neighbours, self.quantiles)
        for o in OBJECTIVES:
            self.held_out[o][at] = cv[o][o]
            self.held_out_pair[o][at] = cv[o]["picks"]
            self.held_out_se[o][at], self.held_out_f1[o][at] = held_out_spread(cv[o], o, weights)
        if self.inner is None:
            return
        scores = nested_scores(counts, weights, frame_s, lam, self.folds, self.min_f1,
                               self.min_recall, self.neighbours, self.quantiles, self.extra)
        inner = {o: scores[o]["value"] for o in OBJECTIVES}
        for o in OBJECTIVES:
            self.inner_se[o][at] = scores[o]["se"]
            self.inner_f1[o][at] = scores[o]["f1"]
            # An outer fold can take this configuration only where its thresholds can be
            # fitted on the fold's training recordings (the inner folds' fits may all exist
            # where that one does not): else its pick would be the first pair, no fit.
            fitted = torch.isfinite(cv[o]["fitted"])
            self.inner[o][at] = torch.where(fitted, inner[o], torch.full_like(inner[o], math.inf))
            held = cv[o]["counts"]
            for k in ("n_good", "tp", "sse", "n_speech"):
                self.outer_counts[o][k][at + (held["recordings"],)] = held[k].double()


def grid_search(recordings: Sequence[Recording], space: SearchSpace = SearchSpace(),
                base: Params = Params(), lam: float = 0.5, dtype: torch.dtype = torch.float32,
                progress: bool = True, keep_all: Optional[str] = None,
                workers: Optional[int] = None,
                folds: Optional[List[List[int]]] = None, nested: bool = False,
                min_f1: float = 0.0, min_recall: float = 0.0, smooth_pairs: int = 0,
                threshold_quantiles: int = 0, smooth_framing: int = 0,
                fallback_recall: Optional[float] = None, extra: int = 0,
                one_se: bool = False) -> GridResult:
    """Every combination of the grid, none sampled or skipped.

    ``base`` gives everything the space does not vary: the ear distance, speed of
    sound and head model, and the options of the methods (``history_s``,
    ``selector_model``, ``scot_width``...).

    Recordings are processed by ``workers`` threads (default: torch's thread count),
    each with one intra-op thread: the per-block ops are too small to share well
    between threads, whole recordings are not. ``keep_all`` names an objective whose
    value for every combination is kept in ``all_values`` (``(V, T, F, S, P)``; for
    small grids and tests). Long runs should flush denormals first
    (``torch.set_flush_denormal(True)``, as the command line does): near-silent frames
    otherwise slow the FFT work several-fold.

    ``folds`` (the held-out recording indices of each fold, e.g. from
    :func:`~torchdoa.tuning.validation.parse_validate`): every configuration is also
    cross-validated from the same counts (``held_out``, ``held_out_pair``); ``nested``
    adds the inner loop of nested cross-validation (:meth:`GridResult.nested`).
    ``min_f1``: no threshold pair whose (training) sigma-weighted F1 is below it can be
    chosen, in-sample or in a fold (:func:`~torchdoa.tuning.validation.floor_f1`);
    ``min_recall`` the same for the sigma-weighted recall. ``smooth_pairs``: a pair is
    chosen by the mean objective of the pairs within that many grid steps of it
    (:func:`~torchdoa.tuning.validation.pick_pairs`; 0, the default: its own).
    ``threshold_quantiles`` K (>= 2; 0: off): only pairs whose low and high are the grid
    values at K-quantiles of the fitting recordings' speech-frame ratios can be chosen
    (:func:`~torchdoa.tuning.validation.quantile_admissible`), in-sample and per fold.
    ``smooth_framing`` R (with ``folds``): the cross-validated rankings, held out and
    nested, take each configuration's mean over the frame sizes and steps within R grid
    steps (:func:`~torchdoa.tuning.validation.framing_mean`; 0, the default: its own).
    ``fallback_recall`` (below ``min_recall``): where no configuration is admissible
    under ``min_recall`` on the recordings a choice is fitted on (all of them for the
    ranking, an outer fold's training recordings for the nested estimate), that choice
    is made under this floor instead (:func:`with_fallback`; the same counts, scored
    twice); ``recall_floors`` says which each used. The last ``extra`` recordings are
    training only (e.g. simulated scenes, ``optimize --train-extra``): in every fit, the
    ranking's, each fold's and each nested inner fold's, and never held out; ``folds``
    must not name them. ``one_se`` (with ``folds``): the cross-validated rankings, held
    out and each nested outer fold's, take the one-standard-error rule
    (:func:`~torchdoa.tuning.validation.one_se_choice`: among the configurations within
    one standard error, over the held-out recordings, of the best one, the one with the
    highest held-out F1) instead of the best value.
    """
    if not recordings:
        raise ValueError("no recordings to search on (is the split empty?)")
    if smooth_framing < 0 or (smooth_framing and not folds):
        raise ValueError("smooth_framing takes R >= 0 and smooths the cross-validated ranking "
                         f"(it needs folds), got {smooth_framing}")
    if one_se and not folds:
        raise ValueError("one_se ranks the cross-validated values: it needs folds (--validate)")
    if not 0 <= extra < len(recordings):
        raise ValueError(f"extra: 0 to {len(recordings) - 1} training-only recordings of "
                         f"{len(recordings)}, got {extra}")
    if folds and any(i >= len(recordings) - extra for held in folds for i in held):
        raise ValueError("the folds hold out a training-only (extra) recording")
    t0 = time.perf_counter()
    fs = recordings[0].sample_rate
    voices, timings = list(space.voice), list(space.timing)
    frames_s, steps = space.grid("frame_s"), space.grid("step")
    pairs = threshold_pairs(space)
    low, high = pairs[:, 0].to(dtype).contiguous(), pairs[:, 1].to(dtype).contiguous()
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    K = max_lag(base.ear_distance_m, fs, base.c)
    if fallback_recall is not None and not 0.0 <= fallback_recall < min_recall:
        raise ValueError(f"the fallback recall floor must be below the recall floor ({min_recall:g}) "
                         f"and >= 0, got {fallback_recall!r}")
    rules = [min_recall] if fallback_recall is None else [min_recall, fallback_recall]
    tables = [GridTable((len(voices), len(timings), len(frames_s), len(steps)), len(pairs),
                        keep_all, folds, nested, len(recordings), min_f1, r,
                        pair_neighbours(pairs, smooth_pairs) if smooth_pairs > 0 else None,
                        quantile_rule(pairs, threshold_quantiles) if threshold_quantiles else None,
                        extra)
              for r in rules]
    audio = [r.audio.to(dtype) for r in recordings]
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
                geometry = FrameGeometry.of(frame_s, steps[0], fs, K, base.history_s)
                model = FrameModel(geometry, timings, voices, base, dtype=dtype)

                def counts(i, L=L, hops=hops, lattice=lattice, model=model):
                    out = recording_counts(recordings[i], audio[i], model, lattice, hops,
                                           low, high, base)
                    bar.update(1)
                    return out

                per_rec = list(pool.map(counts, range(len(recordings))))
                # every rule scores the same counts: the features are computed once
                scored = [table.add(fi, per_rec, weights, frame_s, lam) for table in tables]
                n_eval += scored[0]
    finally:
        torch.set_num_threads(threads)
        bar.close()
    results = [GridResult(space, voices, timings, frames_s, steps, pairs, table.best,
                          table.best_pair, table.mean_finite, n_eval, time.perf_counter() - t0,
                          table.all_values, base, folds, table.held_out, table.held_out_pair,
                          table.inner, table.outer_counts, weights, smooth_framing,
                          held_out_se=table.held_out_se, held_out_f1=table.held_out_f1,
                          inner_se=table.inner_se, inner_f1=table.inner_f1, one_se=one_se)
               for table in tables]
    return results[0] if len(results) == 1 else with_fallback(results[0], results[1], rules)
