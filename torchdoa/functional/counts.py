"""The count algebra of the searches: for many (low, high) pairs at once, the good,
good-speech and squared-error counts of ``low < r < high`` from one sort of a
recording's ratios (differences of cumulative sums at two ``searchsorted``
positions). :func:`torchdoa.functional.metrics.objectives_from_counts` scores them.
"""
from typing import Dict

import torch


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
