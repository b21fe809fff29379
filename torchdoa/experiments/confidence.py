"""Is the confidence calibrated? The DOA error against the confidence of each estimate,
held out.

Each recording in turn is held out. The confidence deciles are cut at the deciles of
the other recordings' speech frames, and the held-out recording's speech frames
are binned by them, so no edge saw the frames it bins; the errors of every fold are
pooled per decile. A calibrated confidence has an error that falls decile by decile.

The gate rows ask the user's question: keep the fraction ``q`` of frames with the
highest confidence, the threshold being the other recordings' ``1 - q`` quantile,
and what is the held-out error of the frames kept?
"""
import math
from dataclasses import dataclass
from typing import Dict, List, Sequence

import torch

from ..core.pipeline import Pipeline
from ..functional.metrics import angular_error
from ..io.config import Params
from ..io.dataset import Recording

GATE_KEEP = (1.0, 0.7, 0.5, 0.3)


@dataclass
class ErrorRow:
    """Pooled held-out errors of one confidence bin or one gate."""

    label: str  # "decile 3" or "keep 50 %"
    n_frames: int
    kept: float  # fraction of the held-out speech frames in this row
    confidence_low: float  # mean over folds of the bin's lower edge (the gate's threshold)
    mae_deg: float
    rmse_deg: float
    median_deg: float
    n_confused: int

    def markdown(self) -> str:
        return (f"| {self.label} | {self.n_frames} | {self.kept:.2f} | {self.confidence_low:.2f} | "
                f"{self.mae_deg:.2f} | {self.rmse_deg:.2f} | {self.median_deg:.2f} | "
                f"{self.n_confused} |")


ERROR_HEADER = ("| bin | frames | fraction | confidence from | MAE (deg) | RMSE (deg) | "
                "median (deg) | front-back |\n|---|---|---|---|---|---|---|---|")


@dataclass
class ConfidenceReport:
    deciles: List[ErrorRow]
    gates: List[ErrorRow]
    per_recording: Dict[str, List[float]]  # id -> RMSE (deg) at each GATE_KEEP


def speech_errors(rec: Recording, params: Params):
    """A recording's speech frames: confidence ``(n,)``, angular error in degrees
    ``(n,)`` and front-back confusion flags ``(n,)``."""
    track = Pipeline(params, rec.sample_rate).estimate(rec.audio)
    speech, truth = rec.labels.frames(track.times)
    error, confused = angular_error(track.azimuth.double(), truth)
    return (track.confidence.double()[speech], torch.rad2deg(error[speech].abs()),
            confused[speech])


def _row(label: str, error: torch.Tensor, confused: torch.Tensor, total: int,
         edge: float) -> ErrorRow:
    n = int(error.numel())
    if n == 0:
        return ErrorRow(label, 0, 0.0, edge, math.nan, math.nan, math.nan, 0)
    return ErrorRow(label, n, n / max(total, 1), edge, float(error.mean()),
                    float(error.square().mean().sqrt()), float(error.median()),
                    int(confused.sum()))


def confidence_report(recordings: Sequence[Recording], params: Params = Params(),
                      bins: int = 10, keep: Sequence[float] = GATE_KEEP) -> ConfidenceReport:
    """Held-out error per confidence decile and per gate (module docstring).

    Args:
        recordings: at least two labelled recordings (one is held out at a time).
        params: the configuration whose estimates and confidences are scored; its
            selector plays no part (every labelled speech frame is scored).
    """
    if len(recordings) < 2:
        raise ValueError("the held-out calibration needs at least two recordings")
    per = {r.id: speech_errors(r, params) for r in recordings}
    q = torch.linspace(0, 1, bins + 1, dtype=torch.float64)[1:-1]
    binned = [([], [], []) for _ in range(bins)]
    gated = [([], [], []) for _ in keep]
    per_recording: Dict[str, List[float]] = {}
    total = 0
    for rec in recordings:
        conf, err, conf_flags = per[rec.id]
        train = torch.cat([per[r.id][0] for r in recordings if r.id != rec.id])
        edges = torch.quantile(train, q)
        which = torch.bucketize(conf, edges, right=True)
        total += int(conf.numel())
        for b in range(bins):
            sel = which == b
            binned[b][0].append(err[sel])
            binned[b][1].append(conf_flags[sel])
            binned[b][2].append(float(edges[b - 1]) if b else 1.0)
        per_recording[rec.id] = []
        for g, frac in enumerate(keep):
            threshold = float(torch.quantile(train, 1.0 - frac)) if frac < 1 else -math.inf
            sel = conf > threshold
            gated[g][0].append(err[sel])
            gated[g][1].append(conf_flags[sel])
            gated[g][2].append(threshold if frac < 1 else 1.0)
            kept = err[sel]
            per_recording[rec.id].append(float(kept.square().mean().sqrt()) if kept.numel()
                                         else math.nan)
    deciles = [_row(f"decile {b + 1}", torch.cat(e), torch.cat(c), total, sum(lo) / len(lo))
               for b, (e, c, lo) in enumerate(binned)]
    gates = [_row(f"keep {frac:.0%}", torch.cat(e), torch.cat(c), total, sum(lo) / len(lo))
             for frac, (e, c, lo) in zip(keep, gated, strict=True)]
    return ConfidenceReport(deciles, gates, per_recording)
