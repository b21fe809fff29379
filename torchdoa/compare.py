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
from dataclasses import asdict, dataclass
from typing import Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch

from .config import Params
from .dataset import Recording
from .framing import frame_geometry
from .latency import CHUNK_S, StreamRun, onset_latencies
from .learn import recording_selector_frames, selector_dataset, train_selector
from .metrics import scores, weighted_objectives
from .pipeline import Pipeline
from .search import pair_counts

SELECTORS = ("srmr", "po", "srmr_causal", "silero", "learned")
# Selectors whose ratio is a probability: their decision is ``p > 0.5`` unless fitted.
PROBABILITY_SELECTORS = ("silero", "learned")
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


def fit_thresholds(ratios: Sequence[torch.Tensor], speech: Sequence[torch.Tensor],
                   sq_err: Sequence[torch.Tensor], weights: torch.Tensor, frame_s: float,
                   objective: str = "joint", lam: float = 0.5, n_quantiles: int = 11) -> tuple:
    """The candidate (low, high) with the best ``objective`` over the given recordings."""
    pairs = candidate_pairs(ratios, n_quantiles)
    f1s, mses, fails = [], [], []
    for r, s, e in zip(ratios, speech, sq_err, strict=True):
        c = pair_counts(r.double(), s, e.double().unsqueeze(0), pairs[:, 0].contiguous(),
                        pairs[:, 1].contiguous())
        sc = scores(c["n_good"], c["n_speech"], c["tp"], c["sse"][0])
        f1s.append(sc["f1"])
        mses.append(sc["mse"])
        fails.append(sc["failed"])
    obj = weighted_objectives(torch.stack(f1s, -1), torch.stack(mses, -1),
                              torch.stack(fails, -1), weights, frame_s, lam)[objective]
    best = int(torch.argmin(obj))
    return float(pairs[best, 0]), float(pairs[best, 1])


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
                      reference: Union[bool, Params] = True,
                      progress: Optional[Callable[[str], None]] = None) -> List[CompareRow]:
    """One :class:`CompareRow` per selector and frame size (see the module docstring),
    after a ``paper`` row: the paper's Table 5 parameters (``Params()`` with the ear
    distance, speed of sound and head of ``params``) or the ``reference`` given, as they
    are, with nothing fitted.

    ``params`` gives the timing method, step, ear distance and history window.
    """
    unknown = set(selectors) - set(SELECTORS)
    if unknown:
        raise ValueError(f"unknown selectors {sorted(unknown)}: expected some of {SELECTORS}")
    if len(recordings) < 2:
        raise ValueError("leave-one-recording-out needs at least 2 recordings")
    fs = recordings[0].sample_rate
    n_rec = len(recordings)
    weights = torch.tensor([r.weight for r in recordings], dtype=torch.float64)
    # models[(i, j)] is trained without recordings i and j (models[(i, i)] without i only):
    # the thresholds of fold i are fitted on predictions for recordings the model never saw.
    models = {}
    nested = fit_probability_thresholds
    if "learned" in selectors:
        data = selector_dataset(recordings, params, frames, selector_tolerance_deg)
        for i in range(n_rec):
            for j in range(i, n_rec) if nested else [i]:
                keep = (data.recording != i) & (data.recording != j)
                models[(i, j)] = models[(j, i)] = train_selector(
                    data.features[keep], data.targets[keep], epochs=selector_epochs)
            if progress is not None:
                progress(f"learned selector: models of fold {i + 1}/{n_rec} trained")
    rows = []
    if reference is not False:
        ref = reference if isinstance(reference, Params) else Params(
            ear_distance_m=params.ear_distance_m, c=params.c, head=params.head)
        ev = Pipeline(ref, fs).evaluate(recordings, lam)
        lat = []
        for rec, track in zip(recordings, ev.tracks, strict=True):
            length, _ = frame_geometry(ref.frame_s, ref.step, fs)
            t = track.times.numpy()
            run_rows = torch.stack([track.times, track.itd.double(), track.azimuth.double(),
                                    track.ratio.double(), track.good.double()], 1).numpy()
            run = StreamRun(run_rows, _availability(t, length, fs, chunk_s), np.zeros(0))
            lat.append(onset_latencies(run, rec.labels, ref.frame_s, tolerance_deg))
        lat = np.concatenate(lat)
        found = lat[~np.isnan(lat)]
        tp = sum(r.n_good * r.precision for r in ev.recordings)
        sae = sum(math.radians(r.mae_deg) * r.n_good * r.precision for r in ev.recordings
                  if r.n_good * r.precision > 0)
        f1_ref = float(sum(r.weight * r.f1 for r in ev.recordings) / weights.sum())
        rows.append(CompareRow("paper", ref.frame_s, f1_ref, ev.objectives["doa"],
                               math.degrees(sae / tp) if tp else math.inf,
                               float(found.mean()) if found.size else math.nan,
                               float(np.median(found)) if found.size else math.nan,
                               int(lat.size), int(found.size)))
    for frame_s in frames:
        p = params.replace(frame_s=frame_s)
        length, _ = frame_geometry(frame_s, p.step, fs)
        base = [recording_selector_frames(rec, p) for rec in recordings]
        speech = [b["speech"] for b in base]
        sq_err = [b["error"].square() for b in base]
        for sel in selectors:
            if sel == "learned":
                with torch.no_grad():
                    fold_ratios = [[models[(i, j if nested else i)](b["features"]).double()
                                    for j, b in enumerate(base)] for i in range(n_rec)]
            else:
                pipe = Pipeline(p.replace(voice=sel), fs)
                shared = [pipe.features(rec.audio)[1].double() for rec in recordings]
                fold_ratios = [shared] * n_rec
            f1, mse, fail, sae, tp = [], [], [], 0.0, 0.0
            latencies = []
            for i, rec in enumerate(recordings):
                train = [j for j in range(n_rec) if j != i]
                ratios = fold_ratios[i]
                if sel in PROBABILITY_SELECTORS and not fit_probability_thresholds:
                    low, high = DECISION
                else:
                    low, high = fit_thresholds([ratios[j] for j in train],
                                               [speech[j] for j in train],
                                               [sq_err[j] for j in train], weights[train],
                                               frame_s, objective, lam)
                r = ratios[i]
                good = (r > low) & (r < high)
                hit = good & speech[i]
                c_tp = float(hit.sum())
                sc = scores(good.sum(), speech[i].sum(), hit.sum(),
                            torch.where(hit, sq_err[i], torch.zeros_like(sq_err[i])).sum())
                f1.append(sc["f1"])
                mse.append(sc["mse"])
                fail.append(sc["failed"])
                sae += float(torch.where(hit, base[i]["error"].abs(),
                                         torch.zeros_like(base[i]["error"])).sum())
                tp += c_tp
                t = base[i]["times"].numpy()
                run_rows = np.stack([t, np.zeros_like(t), base[i]["azimuth"].double().numpy(),
                                     r.numpy(), good.double().numpy()], 1)
                run = StreamRun(run_rows, _availability(t, length, fs, chunk_s), np.zeros(0))
                latencies.append(onset_latencies(run, rec.labels, frame_s, tolerance_deg))
            obj = weighted_objectives(torch.stack(f1), torch.stack(mse), torch.stack(fail),
                                      weights, frame_s, lam)
            f1_mean = float((weights * torch.stack(f1)).sum() / weights.sum())
            lat = np.concatenate(latencies)
            found = lat[~np.isnan(lat)]
            rows.append(CompareRow(sel, frame_s, f1_mean, float(obj["doa"]),
                                   math.degrees(sae / tp) if tp else math.inf,
                                   float(found.mean()) if found.size else math.nan,
                                   float(np.median(found)) if found.size else math.nan,
                                   int(lat.size), int(found.size)))
            if progress is not None:
                progress(f"{sel} at {frame_s:.2f} s: F1 {rows[-1].f1:.3f}, MSE {rows[-1].mse:.4f}")
    return rows


def rows_to_json(rows: Sequence[CompareRow]) -> List[Dict]:
    out = []
    for r in rows:
        d = asdict(r)
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = str(v)
        out.append(d)
    return out
