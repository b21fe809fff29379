"""The talker tracker against issue 17's targets.

1. kemar-dev with ``configs/paper_best.toml`` and the tracker's defaults: RMSE over all
   labelled speech time, coverage (track within 10 deg), false-track share of non-speech
   time, onset to track, per recording and sigma-weighted. The defaults were chosen
   while looking at kemar-dev, so these figures are in-sample.
2. Simulated scenes the defaults never saw (``configs/simulate/table1.toml``, seed 200,
   every head turning 30-45 deg toward the talker, talkers anywhere on the full circle):
   the same metrics, and the front-back confusion share of speech time after the first
   head turn has ended.
3. The TorchScript tracker's compute per frame (1 thread): it runs once per frame hop,
   so a 10 ms chunk that completes a frame pays one step.

    python benchmarks/bench_track.py [--dataset ../shared/data/kemar-dev] [--scenes 8]
"""
import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchdoa.core.pipeline import Pipeline
from torchdoa.core.tracking import (
    TalkerTracker,
    recording_track,
    score_recording_track,
    weighted_track_metrics,
)
from torchdoa.functional.metrics import CONFUSION_BAND_DEG, mirror_azimuth, wrap_angle
from torchdoa.io.config import load_params
from torchdoa.io.dataset import load_dataset
from torchdoa.simulation.scene import SceneConfig, load_material, simulate_dataset

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data" / "kemar-dev"
PAPER = ROOT / "configs" / "paper_best.toml"
TABLE1 = ROOT / "configs" / "simulate" / "table1.toml"
KEYS = ("rmse_deg", "coverage", "false_track_frac", "onset_to_track_s", "front_back_confusion")


def table(title, recs, per, extra=None):
    print(f"\n{title}")
    cols = list(KEYS) + ([] if extra is None else ["front_back_after_turn"])
    print("| recording | weight | " + " | ".join(cols) + " |")
    print("|" + "---|" * (2 + len(cols)))
    for i, (rec, m) in enumerate(zip(recs, per, strict=True)):
        cells = [f"{m[k]:.3f}" for k in KEYS] + ([] if extra is None else [f"{extra[i]:.3f}"])
        print(f"| {rec.id} | {rec.weight:g} | " + " | ".join(cells) + " |")
    w = weighted_track_metrics(per, [r.weight for r in recs])
    cells = [f"{w[k]:.3f}" for k in KEYS]
    if extra is not None:
        fin = [(e, r.weight) for e, r in zip(extra, recs, strict=True) if math.isfinite(e)]
        cells.append(f"{sum(e * wt for e, wt in fin) / max(sum(wt for _, wt in fin), 1e-12):.3f}")
    print("| sigma-weighted | | " + " | ".join(cells) + " |")


def after_turn_confusion(rec, track, columns) -> float:
    """Front-back confusions per speech frame after the first head turn has ended."""
    if rec.yaw is None or rec.yaw.time_s.numel() < 3:
        return math.nan
    end = float(rec.yaw.time_s[2])
    speech, truth = rec.labels.frames(track.times)
    lo, hi = (math.radians(a) for a in CONFUSION_BAND_DEG)
    counted = speech & (track.times >= end) & ((truth.abs() < lo) | (truth.abs() > hi))
    est = torch.deg2rad(columns[:, 0])
    on = (columns[:, 4] > 0) & torch.isfinite(est)
    confused = counted & on & (wrap_angle(est - mirror_azimuth(truth)).abs() < wrap_angle(est - truth).abs())
    return float(confused.sum()) / max(int(counted.sum()), 1)


def run(recs, params):
    tracks = Pipeline(params).evaluate(recs).tracks
    cols = [recording_track(tr, rec, params) for rec, tr in zip(recs, tracks, strict=True)]
    per = [score_recording_track(c, tr.times, rec) for c, tr, rec in zip(cols, tracks, recs, strict=True)]
    return tracks, cols, per


def step_times(params, frames: int = 2000):
    torch.set_num_threads(1)
    m = torch.jit.script(TalkerTracker(params))
    state = m.initial_state()
    g = torch.Generator().manual_seed(0)
    times = []
    yaw = torch.zeros((), dtype=torch.float64)
    for i in range(frames):
        az = torch.tensor(0.5 + 0.05 * float(torch.randn((), generator=g)), dtype=torch.float64)
        t0 = time.perf_counter()
        _, state = m(torch.tensor(i * 0.3, dtype=torch.float64), az, torch.tensor(0.8, dtype=torch.float64),
                     torch.tensor(i % 3 != 0), yaw, state)
        times.append(time.perf_counter() - t0)
    return np.array(times[50:]) * 1e3


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=DEFAULT)
    ap.add_argument("--scenes", type=int, default=8)
    args = ap.parse_args()
    params = load_params(PAPER)
    if (args.dataset / "dataset.json").is_file():
        ds = load_dataset(args.dataset)
        recs = ds.split("train")
        _, _, per = run(recs, params)
        table(f"{ds.name}, paper_best, tracker defaults (in-sample: the defaults were chosen on it)",
              recs, per)
    cfg = SceneConfig.from_toml(TABLE1)
    cfg.sections["head_turn"].update({"prob": 1.0, "count": [1, 2], "angle_deg": [30.0, 45.0],
                                      "toward_talker": 1.0})
    with tempfile.TemporaryDirectory() as tmp:
        simulate_dataset(cfg, load_material(), args.scenes, 200, Path(tmp) / "sim", progress=False)
        sim = load_dataset(Path(tmp) / "sim")
    recs = sim.recordings
    tracks, cols, per = run(recs, params)
    extra = [after_turn_confusion(r, tr, c) for r, tr, c in zip(recs, tracks, cols, strict=True)]
    table(f"simulated, seed 200, {args.scenes} scenes with head turns of 30-45 deg (held out: "
          "never used for the defaults)", recs, per, extra)
    ms = step_times(params)
    print(f"\nTorchScript tracker step, 1 thread: median {np.median(ms):.3f} ms, p99 "
          f"{np.percentile(ms, 99):.3f} ms, max {ms.max():.3f} ms per frame")


if __name__ == "__main__":
    main()
