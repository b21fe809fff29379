"""Cross-validation over the grid's counts: thresholds chosen on the training folds,
scored on the held-out fold.

The grid holds every recording's counts at every (low, high) pair, so a fold is
another reduction over recordings, not new feature work: for each fold the pair
with the best training objective is taken, and the held-out recordings' counts at
that pair are scored together (each recording with the pair of the fold that held it
out), with :func:`~torchdoa.functional.metrics.objectives_from_counts` as everywhere.
"""
import math
import warnings
import weakref
from typing import Dict, List, Optional, Sequence, Tuple

import torch

from ..functional.metrics import OBJECTIVES, objectives_from_counts

SCHEMES = ("loo", "kfold", "split", "none")
# The grid's default threshold rule (``optimize --method grid``): no pair that keeps less
# than 0.7 of the training recordings' speech frames (sigma-weighted recall), and the pair
# chosen by the mean objective of the pairs within 2 grid steps of it. Chosen by nested
# leave-one-recording-out on kemar-dev among the rules measured (benchmarks/README.md,
# "Cross-validated grid"): the first whose nested joint_reg beats the paper's untuned
# configuration. ``--paper-thresholds`` (both 0) is Eq. 15's choice as it is.
ROBUST_MIN_RECALL = 0.7
ROBUST_SMOOTH_PAIRS = 2
# The grid's default ranking under cross-validation (``optimize --rank``): the
# one-standard-error rule (:func:`one_se_choice`), taken from the literature and tried
# once, not chosen among variants. Nested on kemar-dev and on two seeds of fresh scenes
# of its layout (benchmarks/README.md, "The one-standard-error rule") it raised F1 and
# lowered MSE and Eq. 15's joint on all three against the best held-out value ("best",
# the function's default as the paper's choice); on a third seed, run after the choice,
# it raised F1 and lost MSE (one fold took PHAT, which a fan in the head defeats).
ROBUST_RANK = "one-se"


def parse_validate(text: str, n_recordings: int, splits: Optional[Sequence[str]] = None
                   ) -> List[List[int]]:
    """The held-out recordings of each fold for ``--validate`` ``loo``, ``kfold:K``,
    ``split`` (train on split ``train``, hold out ``test``; ``splits`` per recording)
    or ``auto`` (``loo`` up to 20 recordings, ``kfold:5`` above); ``none`` gives no
    folds."""
    if text == "auto":
        text = "loo" if n_recordings <= 20 else "kfold:5"
    if text == "none":
        return []
    if text == "loo":
        folds = [[i] for i in range(n_recordings)]
    elif text.startswith("kfold:"):
        try:
            k = int(text.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"--validate kfold:K takes an integer K, got {text!r}") from None
        if not 2 <= k <= n_recordings:
            raise ValueError(f"kfold:{k} needs 2 <= K <= {n_recordings} (the recordings)")
        # Recording i goes to fold i mod K: deterministic, and balanced in count.
        folds = [list(range(f, n_recordings, k)) for f in range(k)]
    elif text == "split":
        if splits is None:
            raise ValueError("--validate split needs the recordings' splits")
        folds = [[i for i, s in enumerate(splits) if s == "test"]]
        if not folds[0] or len(folds[0]) == n_recordings:
            raise ValueError("--validate split needs recordings in both splits train and "
                             "test: run with --split all")
    else:
        raise ValueError(f"--validate must be loo, kfold:K, split, auto or none, got {text!r}"
                         + (" (sets is for --method track with --train-extra)" if text == "sets" else ""))
    if n_recordings < 2:
        raise ValueError("cross-validation needs at least 2 recordings")
    return folds


def quantile_rule(pairs: torch.Tensor, quantiles: int) -> Dict[str, torch.Tensor]:
    """What :func:`quantile_admissible` needs of a grid's ``(P, 2)`` threshold pairs
    (``lows x highs`` with ``low < high``) for ``quantiles`` K: each pair's low and high
    index, the pair ``(low, highest high)`` of every low, ``(lowest low, high)`` of
    every high, and the widest pair, and the levels ``k / K``."""
    if quantiles < 2:
        raise ValueError(f"threshold quantiles need K >= 2, got {quantiles}")
    lows, highs = torch.unique(pairs[:, 0]), torch.unique(pairs[:, 1])
    li = torch.searchsorted(lows, pairs[:, 0].contiguous())
    hi = torch.searchsorted(highs, pairs[:, 1].contiguous())
    at = torch.full((lows.numel(), highs.numel()), -1, dtype=torch.long)
    at[li, hi] = torch.arange(pairs.size(0))
    top, bottom = at[:, -1], at[0, :]
    if bool((top < 0).any()) or bool((bottom < 0).any()):
        raise ValueError("threshold quantiles need every low below the highest high and the "
                         "lowest low below every high")
    levels = torch.arange(quantiles + 1, dtype=torch.float64) / quantiles
    return {"low_index": li, "high_index": hi, "top": top, "bottom": bottom,
            "widest": at[0, -1], "low_levels": levels[:-1], "high_levels": levels[1:]}


def _first_at_level(cdf: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    """``(..., n)`` nondecreasing shares and ``(K,)`` levels -> ``(..., n)`` True at the
    first index whose share reaches each level (none where no share does)."""
    reach = cdf.unsqueeze(-1) >= levels - 1e-9  # (..., n, K)
    first = reach.to(torch.uint8).argmax(-2)  # (..., K): the first True, 0 where none
    hit = torch.zeros(cdf.shape, dtype=torch.uint8)
    return hit.scatter_reduce(-1, first, reach.any(-2).to(torch.uint8), "amax").bool()


def quantile_admissible(recall: torch.Tensor, weights: torch.Tensor,
                        rule: Dict[str, torch.Tensor]) -> torch.Tensor:
    """Which pairs have both thresholds at quantiles of the fitting recordings' speech
    ratios (``--threshold-quantiles K``): ``(..., P, R)`` per-recording recall at each
    pair and ``(..., R)`` sigmas -> ``(..., P)`` bool.

    The sigma-weighted share of speech frames a pair keeps is the distribution of the
    speech frames' ratios between the grid's lowest low and highest high: ``F(l)``, the
    share at or below ``l``, is ``1 - keep(l, top) / keep(bottom, top)``, and ``G(h)``,
    the share below ``h``, ``keep(bottom, h) / keep(bottom, top)``. The admissible lows
    are the first grid lows with ``F >= k / K`` (``k = 0..K-1``), the highs the first
    grid highs with ``G >= k / K`` (``k = 1..K``): the grid values at (just above) the
    training ratios' quantiles, so a band's width is counted in frames, not in ratio
    units, and the bands are K-quantile bands of what the training recordings hold."""
    w = weights.to(recall.dtype)  # broadcasts against recall, as in floor_f1
    share = (recall * w).sum(-1) / w.sum(-1)  # (..., P)
    total = share[..., rule["widest"]].unsqueeze(-1).clamp(min=1e-12)
    f_low = 1.0 - share[..., rule["top"]] / total
    g_high = share[..., rule["bottom"]] / total
    low_ok = _first_at_level(f_low, rule["low_levels"].to(recall.dtype))
    high_ok = _first_at_level(g_high, rule["high_levels"].to(recall.dtype))
    return low_ok[..., rule["low_index"]] & high_ok[..., rule["high_index"]]


def floor_f1(objectives: Dict[str, torch.Tensor], min_f1: float, min_recall: float = 0.0,
             weights: Optional[torch.Tensor] = None,
             quantiles: Optional[Dict[str, torch.Tensor]] = None) -> Dict[str, torch.Tensor]:
    """The objectives with ``+inf`` wherever the sigma-weighted F1 is below ``min_f1``
    (``--min-f1``), or the sigma-weighted recall (``weights`` ``(recordings,)``, the
    objectives' per-recording ``recall`` ``(..., recordings)``) below ``min_recall``
    (``--min-recall``): a threshold pair that keeps too few frames, or too few of the
    speech frames, cannot win, however accurate they were. With ``quantiles``
    (:func:`quantile_rule`), also wherever a threshold is not at a quantile of the
    speech ratios (:func:`quantile_admissible`). All off leave the paper's objectives
    unchanged."""
    if min_f1 <= 0 and min_recall <= 0 and quantiles is None:
        return objectives
    low = -objectives["classification"] < min_f1
    if min_recall > 0 or quantiles is not None:
        if weights is None:
            raise ValueError("a recall floor and threshold quantiles need the recordings' weights")
        w = weights.to(objectives["recall"].dtype)
    if min_recall > 0:
        recall = (objectives["recall"] * w).sum(-1) / w.sum(-1)
        low = low | (recall < min_recall)
    if quantiles is not None:
        low = low | ~quantile_admissible(objectives["recall"], w, quantiles)
    out = dict(objectives)
    for o in OBJECTIVES:
        out[o] = torch.where(low, torch.full_like(objectives[o], math.inf), objectives[o])
    return out


def pair_neighbours(pairs: torch.Tensor, radius: int) -> torch.Tensor:
    """The threshold pairs within ``radius`` grid steps of each pair, in ``low`` and in
    ``high`` (itself included): ``(P, 2)`` pairs of a grid ``lows x highs`` (those with
    ``low < high``) -> ``(P, (2 radius + 1)^2)`` pair indices, ``-1`` where the grid
    has no such pair (beyond its edge, or ``low >= high``)."""
    lows, highs = torch.unique(pairs[:, 0]), torch.unique(pairs[:, 1])
    i = torch.searchsorted(lows, pairs[:, 0].contiguous())
    j = torch.searchsorted(highs, pairs[:, 1].contiguous())
    grid = torch.full((lows.numel() + 2 * radius, highs.numel() + 2 * radius), -1,
                      dtype=torch.long)
    grid[i + radius, j + radius] = torch.arange(pairs.size(0))
    shifts = range(-radius, radius + 1)
    return torch.stack([grid[i + radius + di, j + radius + dj] for di in shifts for dj in shifts], 1)


def smooth_objective(values: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """Each pair's value replaced by the mean of its neighbours' (:func:`pair_neighbours`):
    ``(..., P)`` -> ``(..., P)``. A neighbour at ``+inf`` (no good frame, or below a
    floor) makes the mean ``+inf``: a pair on the edge of what is admissible loses."""
    # One sparse (P, P) matrix of ones summing each pair's neighbours, instead of
    # gathering (..., P, (2R + 1)^2) values: the nested grid smooths a few rows of ~7500
    # pairs thousands of times, 17x faster this way at 7 rows. Only the stored entries
    # multiply, so an +inf stays +inf and no 0 * inf appears.
    summing, count = _summing_matrix(neighbours, values.dtype)
    n_pairs = neighbours.size(0)
    total = (summing @ values.reshape(-1, n_pairs).T).T.reshape(values.shape)
    return total / count


# The summing matrix of a neighbours tensor, built once per tensor (a search smooths with
# the same one thousands of times); keyed by identity, dropped with the tensor.
_SUMMING: Dict[Tuple[int, torch.dtype], Tuple["weakref.ref[torch.Tensor]", torch.Tensor, torch.Tensor]] = {}


def _summing_matrix(neighbours: torch.Tensor, dtype: torch.dtype) -> Tuple[torch.Tensor, torch.Tensor]:
    key = (id(neighbours), dtype)
    hit = _SUMMING.get(key)
    if hit is not None and hit[0]() is neighbours:
        return hit[1], hit[2]
    valid = neighbours >= 0
    n_pairs = neighbours.size(0)
    rows = torch.arange(n_pairs).unsqueeze(1).expand_as(neighbours)[valid]
    ones = torch.ones(rows.numel(), dtype=dtype)
    summing = torch.sparse_coo_tensor(torch.stack([rows, neighbours[valid]]), ones,
                                      (n_pairs, n_pairs), check_invariants=False).coalesce()
    with warnings.catch_warnings():
        # CSR is "beta" upstream; its CPU product is 5-17x faster than COO's at 1-56 rows
        warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")
        summing = summing.to_sparse_csr()
    count = valid.sum(-1).to(dtype)
    _SUMMING[key] = (weakref.ref(neighbours, lambda _: _SUMMING.pop(key, None)), summing, count)
    return summing, count


def framing_mean(values: torch.Tensor, radius: int) -> torch.Tensor:
    """Each configuration's value replaced by the mean over the frame sizes and steps
    within ``radius`` grid steps of its own, at the same voice and timing
    (``--smooth-framing``): ``(V, T, F, S, ...)`` -> the same shape. Beyond the grid's
    edge there is no neighbour (the mean is over those that exist); a neighbour at
    ``+inf`` makes the mean ``+inf``, as :func:`smooth_objective` does for pairs.

    Why: the cross-validated ranking of many (frame, step) choices picks, in some folds,
    one whose neighbours are much worse, and the folds' picks then scatter; a choice
    whose neighbourhood is good is the steadier one."""
    if radius < 0:
        raise ValueError(f"the framing radius must be >= 0, got {radius}")
    if radius == 0:
        return values
    n_f, n_s = values.shape[2], values.shape[3]
    total = torch.zeros_like(values)
    count = torch.zeros_like(values)
    for df in range(-radius, radius + 1):
        for ds in range(-radius, radius + 1):
            # the slice of configurations that have a neighbour at (f + df, s + ds)
            f0, f1 = max(0, -df), min(n_f, n_f - df)
            s0, s1 = max(0, -ds), min(n_s, n_s - ds)
            if f0 >= f1 or s0 >= s1:
                continue
            total[:, :, f0:f1, s0:s1] += values[:, :, f0 + df:f1 + df, s0 + ds:s1 + ds]
            count[:, :, f0:f1, s0:s1] += 1
    return total / count


def pick_pairs(values: torch.Tensor, neighbours: Optional[torch.Tensor] = None
               ) -> Tuple[torch.Tensor, torch.Tensor]:
    """The pair chosen from ``(..., P)`` values and its value: the ``argmin`` (the first
    of equal values), of the neighbour means when ``neighbours`` are given
    (``--smooth-pairs``); the value is the pair's own, ``+inf`` where no pair is
    admissible."""
    if neighbours is None:
        best = torch.min(values, -1)
        return best.indices, best.values
    smooth = torch.min(smooth_objective(values, neighbours), -1)
    own = values.gather(-1, smooth.indices.unsqueeze(-1)).squeeze(-1)
    return smooth.indices, torch.where(torch.isfinite(smooth.values), own,
                                       torch.full_like(own, math.inf))


def fold_pairs(n_good: torch.Tensor, n_speech: torch.Tensor, tp: torch.Tensor,
               sse: torch.Tensor, weights: torch.Tensor, frame_s: float, lam: float,
               folds: Sequence[Sequence[int]], min_f1: float = 0.0, min_recall: float = 0.0,
               neighbours: Optional[torch.Tensor] = None,
               quantiles: Optional[Dict[str, torch.Tensor]] = None) -> Dict[str, torch.Tensor]:
    """Each fold's best pair on its training recordings, for every objective: counts
    ``(P, R)`` (``n_speech`` ``(R,)``) -> per objective ``(folds,)`` pair indices (the
    first of equal values, as the grid's ``argmin``)."""
    return fold_fits(n_good, n_speech, tp, sse, weights, frame_s, lam, folds, min_f1, min_recall,
                     neighbours, quantiles)[0]


def fold_fits(n_good: torch.Tensor, n_speech: torch.Tensor, tp: torch.Tensor,
              sse: torch.Tensor, weights: torch.Tensor, frame_s: float, lam: float,
              folds: Sequence[Sequence[int]], min_f1: float = 0.0, min_recall: float = 0.0,
              neighbours: Optional[torch.Tensor] = None,
              quantiles: Optional[Dict[str, torch.Tensor]] = None
              ) -> Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]]:
    """:func:`fold_pairs` and, per objective, each fold's ``(folds,)`` training value at
    its pick (``+inf`` where no pair is admissible on its training recordings).
    ``neighbours``: pick by the neighbour means (:func:`pick_pairs`); ``quantiles``:
    only pairs at quantiles of each fold's training ratios (:func:`quantile_admissible`).

    The folds' training sets are gathered into one ``(folds, P, R - k)`` batch where
    they are of one size (leave-one-out), so the fits are one call."""
    n = n_good.size(-1)
    trains = [[i for i in range(n) if i not in held] for held in folds]
    if len({len(t) for t in trains}) == 1:
        idx = torch.tensor(trains)  # (F, R - k)
        obj = objectives_from_counts(n_good[:, idx].transpose(0, 1),
                                     n_speech[idx].unsqueeze(1), tp[:, idx].transpose(0, 1),
                                     sse[:, idx].transpose(0, 1), weights[idx].unsqueeze(1),
                                     frame_s, lam)
        obj = floor_f1(obj, min_f1, min_recall, weights[idx].unsqueeze(1), quantiles)
        best = {o: pick_pairs(obj[o], neighbours) for o in OBJECTIVES}
        return ({o: b[0] for o, b in best.items()}, {o: b[1] for o, b in best.items()})
    picks: Dict[str, List[torch.Tensor]] = {o: [] for o in OBJECTIVES}
    values: Dict[str, List[torch.Tensor]] = {o: [] for o in OBJECTIVES}
    for train in trains:
        t = torch.tensor(train)
        obj = floor_f1(objectives_from_counts(n_good[:, t], n_speech[t], tp[:, t], sse[:, t],
                                              weights[t], frame_s, lam), min_f1, min_recall, weights[t],
                       quantiles)
        for o in OBJECTIVES:
            pick, value = pick_pairs(obj[o], neighbours)
            picks[o].append(pick)
            values[o].append(value)
    return ({o: torch.stack(p, -1) for o, p in picks.items()},
            {o: torch.stack(v, -1) for o, v in values.items()})


def held_out_counts(counts: Dict[str, torch.Tensor], picks: torch.Tensor,
                    folds: Sequence[Sequence[int]]) -> Dict[str, torch.Tensor]:
    """The held-out recordings' counts at their fold's pick: ``(C, R)`` counts (``C``
    threshold pairs, or configurations; ``n_speech`` may be ``(R,)``) and ``(folds,)``
    picks -> ``(R',)`` counts of the recordings some fold holds out, in recording
    order, with ``"recordings"`` their indices."""
    owner = {i: f for f, held in enumerate(folds) for i in held}
    recs = sorted(owner)
    pick = torch.tensor([int(picks[owner[i]]) for i in recs])
    idx = torch.tensor(recs)
    out = {k: counts[k][pick, idx] if counts[k].dim() == 2 else counts[k][idx]
           for k in ("n_good", "tp", "sse", "n_speech")}
    out["recordings"] = idx
    return out


def cross_validate(counts: Dict[str, torch.Tensor], weights: torch.Tensor, frame_s: float,
                   lam: float, folds: Sequence[Sequence[int]], min_f1: float = 0.0,
                   min_recall: float = 0.0, neighbours: Optional[torch.Tensor] = None,
                   quantiles: Optional[Dict[str, torch.Tensor]] = None
                   ) -> Dict[str, Dict[str, torch.Tensor]]:
    """One configuration's cross-validated scores from its counts at every pair
    (``n_good``, ``tp``, ``sse`` ``(P, R)``, ``n_speech`` ``(R,)``).

    Returns, per objective fitted on the training folds, its held-out objectives (the
    four of ``OBJECTIVES``, and the held-out recordings' ``f1``, ``mse``...), the
    ``picks`` ``(folds,)``, their training values ``fitted`` ``(folds,)`` (``+inf``
    where a fold admits no pair), the held-out ``recordings`` and their ``counts``. The
    training fits obey ``min_f1`` (:func:`floor_f1`); the held-out scores do not. A
    fold whose training recordings admit no pair (every one ``+inf``: a recording
    without a good speech frame, or the F1 floor out of reach) makes the objectives
    ``+inf``. ``neighbours``: the training fits pick by neighbour means
    (:func:`pick_pairs`).
    """
    picks, fitted = fold_fits(counts["n_good"], counts["n_speech"], counts["tp"], counts["sse"],
                              weights, frame_s, lam, folds, min_f1, min_recall, neighbours,
                              quantiles)
    out = {}
    for o in OBJECTIVES:
        held = held_out_counts(counts, picks[o], folds)
        res = objectives_from_counts(held["n_good"], held["n_speech"], held["tp"], held["sse"],
                                     weights[held["recordings"]], frame_s, lam)
        if not bool(torch.isfinite(fitted[o]).all()):
            # A fold with no admissible pair on its training recordings has no pick: the
            # configuration fails there, as a trial the paper ends.
            for k in OBJECTIVES:
                res[k] = torch.full_like(res[k], math.inf)
        res["picks"] = picks[o]
        res["fitted"] = fitted[o]
        res["recordings"] = held["recordings"]
        res["counts"] = held
        out[o] = res
    return out


def recording_values(scored: Dict[str, torch.Tensor], objective: str) -> torch.Tensor:
    """Each recording's share of an objective: ``(..., recordings)`` from
    :func:`~torchdoa.functional.metrics.objectives_from_counts`' per-recording ``f1``,
    ``mse`` and ``failed``, whose sigma-weighted mean the objective is (``-f1`` for
    ``classification``, ``mse`` for ``doa``, ``mse / f1`` for ``joint``; ``joint_reg`` is
    ``joint`` plus a constant, so its spread over recordings is ``joint``'s). ``+inf``
    where a recording fails."""
    f1, mse = scored["f1"].to(torch.float64), scored["mse"].to(torch.float64)
    if objective == "classification":
        value = -f1
    elif objective == "doa":
        value = mse
    else:
        value = mse / f1
    return torch.where(scored["failed"], torch.full_like(value, math.inf), value)


def weighted_standard_error(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The standard error of a sigma-weighted mean over recordings, each recording one
    unit: ``(..., R)`` values and ``(R,)`` (or ``(..., R)``) weights -> ``(...)``,
    ``sqrt(R / (R - 1) sum_r w_r^2 (x_r - m)^2) / sum_r w_r`` with ``m`` the weighted
    mean (``s / sqrt(R)`` for equal weights). ``+inf`` where a value is not finite; 0
    with one recording (no spread to measure)."""
    w = weights.to(torch.float64).expand_as(values)
    finite = torch.isfinite(values).all(-1)
    x = torch.where(torch.isfinite(values), values.to(torch.float64), torch.zeros_like(w))
    total = w.sum(-1)
    mean = (w * x).sum(-1, keepdim=True) / total.unsqueeze(-1)
    n = values.size(-1)
    var = (w.square() * (x - mean).square()).sum(-1) * (n / (n - 1) if n > 1 else 0.0)
    se = var.sqrt() / total
    return torch.where(finite, se, torch.full_like(se, math.inf))


def held_out_spread(scored: Dict[str, torch.Tensor], objective: str,
                    weights: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """What :func:`one_se_choice` needs of one cross-validated ``objective`` beside its
    value: the standard error over the held-out recordings and the held-out F1, from
    :func:`cross_validate`'s result for it (``weights``: the sigma of the recordings it
    indexes, ``scored["recordings"]``)."""
    se = weighted_standard_error(recording_values(scored, objective), weights[scored["recordings"]])
    return se, -scored["classification"]


def one_se_choice(values: torch.Tensor, se: torch.Tensor, f1: torch.Tensor) -> torch.Tensor:
    """The one-standard-error rule (Breiman et al. 1984, *Classification and Regression
    Trees*, 3.4.3; Hastie, Tibshirani and Friedman, *The Elements of Statistical
    Learning*, 7.10): among the configurations whose cross-validated value is within one
    standard error of the best's, the most conservative, here the one that keeps the
    talker's frames best (the highest held-out F1; the first of equal ones).

    Why: ranking thousands of configurations by a value measured on a few recordings
    favours the one the noise of those recordings flatters (issue 14's narrow bands);
    the configurations that the recordings cannot tell from it are as good a guess, and
    of those the one keeping the most speech frames degrades least on new recordings.

    Args:
        values: ``(C, ...)`` cross-validated values (lower is better; ``+inf``
            inadmissible).
        se: ``(C, ...)`` their standard errors over the held-out recordings
            (:func:`weighted_standard_error`).
        f1: ``(C, ...)`` their held-out sigma-weighted F1.

    Returns ``(...)`` configuration indices; the ``argmin`` where nothing is admissible.
    """
    best = torch.argmin(values, 0)
    low = values.gather(0, best.unsqueeze(0))
    bound = low + se.gather(0, best.unsqueeze(0))
    near = torch.isfinite(values) & (values <= bound)
    key = torch.where(near, f1.to(torch.float64), torch.full_like(values, -math.inf, dtype=torch.float64))
    choice = torch.argmax(key, 0)
    return torch.where(torch.isfinite(low.squeeze(0)), choice, best)


def within_one_se(values: torch.Tensor, se: torch.Tensor) -> torch.Tensor:
    """``(C,)`` bool: the admissible configurations whose value is within one standard
    error of the best's (:func:`one_se_choice` chooses among them)."""
    best = torch.argmin(values)
    return torch.isfinite(values) & (values <= values[best] + se[best])


def one_se_summary(values: torch.Tensor, se: torch.Tensor, f1: torch.Tensor) -> Dict[str, float]:
    """What :func:`one_se_choice` sees among ``(C,)`` values, standard errors and held-out
    F1: the best value, its standard error, how many lie within it (``within``) and the
    value and F1 of the one it takes."""
    best, chosen = int(torch.argmin(values)), int(one_se_choice(values, se, f1))
    return {"best_value": float(values[best]), "standard_error": float(se[best]),
            "within": int(within_one_se(values, se).sum()), "best_f1": float(f1[best]),
            "chosen_value": float(values[chosen]), "chosen_f1": float(f1[chosen])}


def nested_scores(counts: Dict[str, torch.Tensor], weights: torch.Tensor, frame_s: float,
                  lam: float, folds: Sequence[Sequence[int]], min_f1: float = 0.0,
                  min_recall: float = 0.0, neighbours: Optional[torch.Tensor] = None,
                  quantiles: Optional[Dict[str, torch.Tensor]] = None, extra: int = 0
                  ) -> Dict[str, Dict[str, torch.Tensor]]:
    """The inner loop of nested cross-validation for one configuration: for each outer
    fold, the configuration's leave-one-recording-out objective on that fold's
    training recordings alone (the held-out recordings take no part). The last
    ``extra`` recordings are training only (e.g. simulated scenes): in every inner
    fold's training, never held out.

    Returns per objective ``{"value", "se", "f1"}``, each ``(folds,)``: the inner
    values, which the outer fold's search ranks the configurations by
    (:func:`nested_choice`), their standard errors over the inner held-out recordings
    (:func:`weighted_standard_error`) and their held-out F1, which
    :func:`one_se_choice` takes as well."""
    n = counts["n_good"].size(-1)
    out: Dict[str, Dict[str, List[torch.Tensor]]] = {o: {"value": [], "se": [], "f1": []}
                                                     for o in OBJECTIVES}
    for held in folds:
        train = torch.tensor([i for i in range(n) if i not in held])
        sub = {k: counts[k][..., train] for k in ("n_good", "tp", "sse")}
        sub["n_speech"] = counts["n_speech"][train]
        inner = cross_validate(sub, weights[train], frame_s, lam,
                               [[j] for j, i in enumerate(train.tolist()) if i < n - extra],
                               min_f1, min_recall, neighbours, quantiles)
        for o in OBJECTIVES:
            se, f1 = held_out_spread(inner[o], o, weights[train])
            out[o]["value"].append(inner[o][o])
            out[o]["se"].append(se)
            out[o]["f1"].append(f1)
    return {o: {k: torch.stack(v) for k, v in d.items()} for o, d in out.items()}


def nested_choice(inner: torch.Tensor, outer: Dict[str, torch.Tensor],
                  folds: Sequence[Sequence[int]], choice: Optional[torch.Tensor] = None
                  ) -> Dict[str, torch.Tensor]:
    """Each outer fold's pick and the counts of its held-out recordings under it.

    Args:
        inner: ``(configurations, folds)`` inner values (:func:`nested_scores`).
        outer: ``n_good``, ``tp``, ``sse``, ``n_speech`` ``(configurations, R)``: each
            recording's counts at the thresholds its (outer) fold fitted on the others.
        choice: ``(folds,)`` each fold's configuration, where another rule than the
            ``argmin`` of ``inner`` chose it (:func:`one_se_choice`).

    Returns ``choice`` ``(folds,)`` configuration indices and the ``(R,)`` counts of the
    recordings the folds hold out, each under its fold's choice (``recordings``).
    """
    if choice is None:
        choice = torch.argmin(inner, 0)
    out = held_out_counts(outer, choice, folds)
    out["choice"] = choice
    return out
