"""Thresholds chosen on some recordings and used on others: the ``(low, high)`` fit
of leave-one-recording-out (``compare``, ``latency --held-out``), and with a
confidence gate its ``min_confidence`` fitted beside them."""
import math
from typing import Dict, List, Sequence, Tuple

import torch

from ..core.pipeline import Pipeline
from ..functional.counts import pair_counts
from ..functional.metrics import angular_error, objectives_from_counts
from ..functional.voice import OPEN_HIGH
from ..io.config import Params
from ..io.dataset import Recording
from ..selectors import get_selector
from .validation import floor_f1


def candidate_pairs(ratios: Sequence[torch.Tensor], n: int = 11) -> torch.Tensor:
    """(low, high) candidates with ``low < high`` from quantiles of the pooled finite
    ratios (plus 0 and infinity), the same rule for every selector: ``(P, 2)``.

    Deciles by default: a finer set lets a fit on a few recordings pick a thin band of
    frames that happened to be accurate there, which does not carry over."""
    pooled = torch.cat([r.double().flatten() for r in ratios])
    pooled = pooled[torch.isfinite(pooled)]
    q = torch.quantile(pooled, torch.linspace(0, 1, n, dtype=torch.float64)) if pooled.numel() \
        else torch.zeros(0, dtype=torch.float64)
    edges = torch.unique(torch.cat([torch.tensor([0.0, math.inf], dtype=torch.float64), q]))
    lo, hi = torch.meshgrid(edges, edges, indexing="ij")
    keep = lo < hi
    # The lowest edge slightly below the smallest ratio, so "everything" is a candidate.
    return torch.stack([lo[keep] - 1e-12 * lo[keep].abs(), hi[keep]], 1)


def pair_objectives(ratios: Sequence[torch.Tensor], speech: Sequence[torch.Tensor],
                    sq_err: Sequence[torch.Tensor], pairs: torch.Tensor, weights: torch.Tensor,
                    frame_s: float, lam: float = 0.5) -> Dict[str, torch.Tensor]:
    """The objectives (:func:`~torchdoa.functional.metrics.objectives_from_counts`) of
    every ``(P, 2)`` (low, high) pair over the given recordings (each ``(frames,)``)."""
    counts = [pair_counts(r.double(), s, e.double().unsqueeze(0), pairs[:, 0].contiguous(),
                          pairs[:, 1].contiguous())
              for r, s, e in zip(ratios, speech, sq_err, strict=True)]
    obj = objectives_from_counts(torch.stack([c["n_good"] for c in counts], -1),
                                 torch.stack([c["n_speech"].expand(pairs.size(0)) for c in counts], -1),
                                 torch.stack([c["tp"] for c in counts], -1),
                                 torch.stack([c["sse"][0] for c in counts], -1),
                                 weights, frame_s, lam)
    return obj


def floored(obj: Dict[str, torch.Tensor], objective: str, min_recall: float,
            weights: torch.Tensor) -> torch.Tensor:
    """``(P,)`` ``objective`` of :func:`pair_objectives`, ``+inf`` where the
    sigma-weighted recall is below ``min_recall`` while some pair meets it
    (:func:`~torchdoa.tuning.validation.floor_f1`; no pair meeting it: unfloored)."""
    value = floor_f1(obj, 0.0, min_recall, weights)[objective]
    return value if bool(torch.isfinite(value).any()) else obj[objective]


def fit_thresholds(ratios: Sequence[torch.Tensor], speech: Sequence[torch.Tensor],
                   sq_err: Sequence[torch.Tensor], weights: torch.Tensor, frame_s: float,
                   objective: str = "joint", lam: float = 0.5, n_quantiles: int = 11,
                   min_recall: float = 0.0) -> tuple:
    """The candidate (low, high) with the best ``objective`` over the given recordings
    (none below the recall floor ``min_recall``, while one is above it)."""
    pairs = candidate_pairs(ratios, n_quantiles)
    obj = floored(pair_objectives(ratios, speech, sq_err, pairs, weights, frame_s, lam),
                  objective, min_recall, weights)
    best = int(torch.argmin(obj))
    return float(pairs[best, 0]), float(pairs[best, 1])


# The gate thresholds a fit tries besides its floor 1 (off): these quantiles of the
# fitting recordings' speech frames' confidences (a gate drops at most half of them).
GATE_QUANTILES = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)


def gated(ratio: torch.Tensor, gate: torch.Tensor, min_confidence: float) -> torch.Tensor:
    """A gated selector's ratio: ``ratio`` where ``gate > min_confidence``, 0 elsewhere
    (:class:`~torchdoa.selectors.gated.ConfidenceGated`), each ``(frames,)``."""
    return torch.where(gate > min_confidence, ratio, torch.zeros_like(ratio))


def fit_gated_thresholds(ratios: Sequence[torch.Tensor], gates: Sequence[torch.Tensor],
                         speech: Sequence[torch.Tensor], sq_err: Sequence[torch.Tensor],
                         weights: torch.Tensor, frame_s: float, objective: str = "joint",
                         lam: float = 0.5, n_quantiles: int = 11, min_recall: float = 0.0,
                         quantiles: Sequence[float] = GATE_QUANTILES) -> tuple:
    """``(low, high, min_confidence)`` of a confidence-gated selector, fitted together.

    ``ratios``: the selector's ratio with the gate at its floor (``min_confidence``
    1), ``gates``: the gate's confidence, each ``(frames,)`` per recording. The
    gate's candidates are 1 and the ``quantiles`` of the speech frames' confidences;
    the (low, high) candidates those of :func:`fit_thresholds` on the floor's ratios,
    the same for every gate, so that the fit compares like with like (ties go to the
    weaker gate). The recall floor ``min_recall`` holds while some candidate meets it."""
    pairs = candidate_pairs(ratios, n_quantiles)
    pooled = torch.cat([g.double()[s] for g, s in zip(gates, speech, strict=True)])
    levels = [1.0] + (torch.quantile(pooled, torch.tensor(quantiles, dtype=torch.float64)).tolist()
                      if pooled.numel() else [])
    objs = [pair_objectives([gated(r.double(), g.double(), c)
                             for r, g in zip(ratios, gates, strict=True)],
                            speech, sq_err, pairs, weights, frame_s, lam) for c in levels]
    # The recall floor over every (gate, pair) candidate at once, as fit_thresholds' over pairs.
    stacked = {k: torch.stack([o[k] for o in objs]) for k in objs[0]}
    value = floored(stacked, objective, min_recall, weights)  # (gates, P)
    g, k = divmod(int(torch.argmin(value)), pairs.size(0))
    return float(pairs[k, 0]), float(pairs[k, 1]), float(levels[g])


def fit_without(i: int, ratios: Sequence[torch.Tensor], speech: Sequence[torch.Tensor],
                sq_err: Sequence[torch.Tensor], weights: torch.Tensor, frame_s: float,
                objective: str = "joint", lam: float = 0.5, min_recall: float = 0.0) -> tuple:
    """:func:`fit_thresholds` over every recording but ``i`` (fold ``i`` of
    leave-one-recording-out)."""
    train = [j for j in range(len(ratios)) if j != i]
    return fit_thresholds([ratios[j] for j in train], [speech[j] for j in train],
                          [sq_err[j] for j in train], weights[train], frame_s, objective, lam,
                          min_recall=min_recall)


def fit_gated_without(i: int, ratios: Sequence[torch.Tensor], gates: Sequence[torch.Tensor],
                      speech: Sequence[torch.Tensor], sq_err: Sequence[torch.Tensor],
                      weights: torch.Tensor, frame_s: float, objective: str = "joint",
                      lam: float = 0.5, min_recall: float = 0.0) -> tuple:
    """:func:`fit_gated_thresholds` over every recording but ``i``."""
    train = [j for j in range(len(ratios)) if j != i]
    return fit_gated_thresholds([ratios[j] for j in train], [gates[j] for j in train],
                                [speech[j] for j in train], [sq_err[j] for j in train],
                                weights[train], frame_s, objective, lam, min_recall=min_recall)


def held_out_thresholds(recordings: Sequence[Recording], params: Params,
                        objective: str = "joint", lam: float = 0.5) -> List[Tuple[float, float]]:
    """Leave-one-recording-out thresholds of ``params``' ratio selector at its framing:
    entry ``i`` is the ``(low, high)`` that :func:`fit_thresholds` picks on every
    recording but ``i`` (so recording ``i`` can be scored with thresholds that never
    saw its labels). An open upper end (``inf``) is returned as :data:`OPEN_HIGH`."""
    if len(recordings) < 2:
        raise ValueError("leave-one-recording-out needs at least 2 recordings")
    if get_selector(params.voice).probability:
        raise ValueError(f"held-out thresholds are fitted for the ratio selectors srmr, po "
                         f"and srmr_causal, not '{params.voice}'")
    pipe = Pipeline(params, recordings[0].sample_rate)
    tracks = [pipe.estimate(rec.audio) for rec in recordings]
    frames_of = [track_frames(t, rec) for t, rec in zip(tracks, recordings, strict=True)]
    ratios = [t.ratio.double() for t in tracks]
    speech = [f["speech"] for f in frames_of]
    sq_err = [f["error"].square() for f in frames_of]
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    out = []
    for i in range(len(recordings)):
        low, high = fit_without(i, ratios, speech, sq_err, weights, params.frame_s, objective,
                                lam)
        out.append((low, min(high, OPEN_HIGH)))
    return out


def track_frames(track, rec: Recording) -> Dict[str, torch.Tensor]:
    """A track's frames against the labels: ``speech``, azimuth ``error`` (rad, as the
    pipeline scores it), ``confused``, ``times`` and ``azimuth``, each ``(frames,)``."""
    speech, truth = rec.labels.frames(track.times)
    error, confused = angular_error(track.azimuth.double(), truth)
    return {"speech": speech, "error": error, "confused": confused, "times": track.times,
            "azimuth": track.azimuth}
