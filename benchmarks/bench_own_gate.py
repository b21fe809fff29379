"""Held out on kemar-dev: a confidence gate that reads the timing's own correlation,
for PHAT and for the learned band weighting (issue 15), behind the srmr+silero selector.

The `confidence` selectors read PHAT's peak ratio (`confidence_timing`), whatever the
timing. This script measures what a gate on the timing's own peak ratio (the track's
`confidence` column) would give, before it is built into the selectors: per
leave-one-recording-out fold, the fold's network is trained on the other seven
recordings (and `--extra` simulated scenes, as `compare --weighting-extra`), the srmr
band (low and high at deciles of the training speech-frame ratios) and the minimum
confidence (1, i.e. off, or a quantile of the training speech frames' confidences)
are fitted for the joint objective on the training recordings with the grid's recall
floor (0.7, sigma-weighted), and the held-out recording is scored with them.

    torchdoa simulate --config configs/simulate/weighting_training.toml --scenes 8 --seed 7 -o sim-weighting/
    python benchmarks/bench_own_gate.py [--dataset ../shared/data/kemar-dev] [--extra sim-weighting/] \\
        [--frame 0.34] [--nets DIR]
"""
import argparse
import itertools
import math
from pathlib import Path

import numpy as np
import torch

from torchdoa.core.pipeline import Pipeline
from torchdoa.functional.metrics import frontal_azimuth, objectives_from_counts
from torchdoa.io.config import Params
from torchdoa.io.dataset import load_dataset
from torchdoa.tuning.validation import ROBUST_MIN_RECALL, floor_f1
from torchdoa.tuning.weighting_training import fit_weighting
from torchdoa.weightings.learned_phat import load_weighting, save_weighting

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data" / "kemar-dev"
CONFIDENCE_QUANTILES = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)


def frame_table(rec, params, net):
    """Per frame: the srmr+silero ratio, the timing's own peak ratio, speech, squared error."""
    tr = Pipeline(params, rec.sample_rate, weighting=net).estimate(rec.audio)
    speech, truth = rec.labels.frames(tr.times)
    err = tr.azimuth.double() - frontal_azimuth(truth)
    return {"ratio": tr.ratio.double(), "conf": tr.confidence.double(), "speech": speech,
            "sq": err.square()}


def counts(tables, lows, highs, confs):
    """``(candidates, recordings)`` n_good, n_speech, tp, sse for every (low, high, c)."""
    out = {k: [] for k in ("n_good", "tp", "sse")}
    for t in tables:
        keep = ((t["ratio"] > lows[:, None]) & (t["ratio"] < highs[:, None])
                & (t["conf"] > confs[:, None]))
        good_speech = keep & t["speech"]
        out["n_good"].append(keep.sum(-1).double())
        out["tp"].append(good_speech.sum(-1).double())
        out["sse"].append((t["sq"] * good_speech).sum(-1))
    res = {k: torch.stack(v, -1) for k, v in out.items()}
    res["n_speech"] = torch.tensor([float(t["speech"].sum()) for t in tables], dtype=torch.float64)
    return res


def fold(tables, weights, i, frame_s, gate):
    """Fit (low, high, c) on every recording but ``i``; score ``i``: f1, mse, mae (deg)."""
    train = [j for j in range(len(tables)) if j != i]
    ratios = torch.cat([tables[j]["ratio"][tables[j]["speech"] & (tables[j]["ratio"] > 0)] for j in train])
    q = torch.quantile(ratios, torch.linspace(0, 1, 11, dtype=torch.float64))
    q[0], q[-1] = 0.0, math.inf
    confs = [1.0]
    if gate:
        c = torch.cat([tables[j]["conf"][tables[j]["speech"]] for j in train])
        confs += torch.quantile(c, torch.tensor(CONFIDENCE_QUANTILES, dtype=torch.float64)).tolist()
    cand = [(lo, hi, c) for (lo, hi), c in itertools.product(itertools.combinations(q.tolist(), 2), confs)]
    lows, highs, cs = (torch.tensor(x, dtype=torch.float64) for x in zip(*cand, strict=True))
    cnt = counts([tables[j] for j in train], lows, highs, cs)
    w = weights[train]
    obj = floor_f1(objectives_from_counts(cnt["n_good"], cnt["n_speech"], cnt["tp"], cnt["sse"], w, frame_s),
                   0.0, ROBUST_MIN_RECALL, w)
    k = int(torch.argmin(obj["joint"]))
    one = counts([tables[i]], lows[k:k + 1], highs[k:k + 1], cs[k:k + 1])
    s = objectives_from_counts(one["n_good"], one["n_speech"], one["tp"], one["sse"],
                               weights[i:i + 1], frame_s)
    t = tables[i]
    kept = (t["ratio"] > lows[k]) & (t["ratio"] < highs[k]) & (t["conf"] > cs[k]) & t["speech"]
    mae = math.degrees(float(t["sq"][kept].sqrt().mean())) if bool(kept.any()) else math.inf
    return float(s["f1"][0, 0]), float(s["mse"][0, 0]), mae, (float(lows[k]), float(highs[k]), float(cs[k]))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=DEFAULT)
    ap.add_argument("--extra", type=Path, default=None, help="simulated scenes for the fold networks")
    ap.add_argument("--frame", type=float, default=0.34)
    ap.add_argument("--nets", type=Path, default=None, help="keep (and reuse) the fold networks here")
    args = ap.parse_args()
    ds = load_dataset(args.dataset)
    recs = ds.recordings
    extra = load_dataset(args.extra).recordings if args.extra else []
    weights = torch.tensor([r.weight for r in recs], dtype=torch.float64)
    base = Params(voice="srmr+silero", frame_s=args.frame, ear_distance_m=ds.ear_distance_m)
    rows = {}
    for timing in ("phat", "learned_phat"):
        p = base.replace(timing=timing)
        for gate in (False, True):
            rows[(timing, gate)] = []
        for i, rec in enumerate(recs):
            net = None
            if timing == "learned_phat":
                path = args.nets / f"{rec.id}.pt" if args.nets else None
                if path is not None and path.exists():
                    net = load_weighting(path)
                else:
                    net = fit_weighting([r for j, r in enumerate(recs) if j != i], p, [args.frame],
                                        extra=extra)
                    if path is not None:
                        path.parent.mkdir(parents=True, exist_ok=True)
                        save_weighting(net, path, {"held_out": rec.id})
            tables = [frame_table(r, p, net) for r in recs]
            for gate in (False, True):
                rows[(timing, gate)].append(fold(tables, weights, i, args.frame, gate))
            print(f"{timing}: fold {i + 1}/{len(recs)}", flush=True)
    print(f"\nsrmr+silero at {args.frame:g} s, kemar-dev leave-one-recording-out (held out), "
          f"thresholds fitted for joint with a recall floor of {ROBUST_MIN_RECALL:g}; MAE in deg")
    print("| timing | gate | F1 | MSE (rad^2) | RMSE (deg) | " + " | ".join(r.id for r in recs) + " |")
    print("|" + "---|" * (5 + len(recs)))
    w = weights.numpy()
    for (timing, gate), v in rows.items():
        f1 = np.array([a[0] for a in v])
        mse = np.array([a[1] for a in v])
        wf, wm = (w * f1).sum() / w.sum(), (w * mse).sum() / w.sum()
        print(f"| {timing} | {'own peak ratio' if gate else 'none'} | {wf:.3f} | {wm:.4f} | "
              f"{math.degrees(math.sqrt(wm)):.1f} | " + " | ".join(f"{a[2]:.2f}" for a in v) + " |")


if __name__ == "__main__":
    main()
