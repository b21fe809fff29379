"""The full Table 2 grid (joint_reg) and TPE on kemar-dev's train split.

    python benchmarks/bench_search.py [--dataset ...] [--tpe-trials 1000 5000] [--sample 200]
        [--validate loo]

With ``--validate`` the grid runs a second time with that cross-validation (the same
features, thresholds fitted per fold from the counts): the row gives its time and
its ratio to the plain grid's, and the held-out joint_reg of the configuration it
ranks first.
"""
import argparse
import math
import random
import tempfile
import time
from pathlib import Path

import torch

from torchdoa.config import Params, SearchSpace
from torchdoa.dataset import load_dataset
from torchdoa.pipeline import Pipeline
from torchdoa.search import grid_search, threshold_pairs, tpe_search

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "kemar-dev"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=str(DEFAULT))
    ap.add_argument("--sample", type=int, default=200)
    ap.add_argument("--tpe-trials", type=int, nargs="*", default=[1000, 5000])
    ap.add_argument("--skip-grid", action="store_true")
    ap.add_argument("--validate", default="",
                    help="also the cross-validated grid (loo, kfold:K)")
    ap.add_argument("--continuous", type=int, default=0,
                    help="also this many TPE trials with continuous frame and step")
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch.set_flush_denormal(True)  # as the command line does
    ds = load_dataset(args.dataset)
    recs = ds.split("train")
    D = ds.ear_distance_m or 0.18
    space = SearchSpace()
    rows = []
    if not args.skip_grid:
        res = grid_search(recs, space, Params(ear_distance_m=D))
        best = res.argbest("joint_reg").replace(ear_distance_m=D)
        value = Pipeline(best, ds.sample_rate).evaluate(recs).objectives["joint_reg"]
        rows.append(("grid, every combination", res.n_evaluated, res.wall_s,
                     res.n_evaluated / res.wall_s, best, value))
        if args.validate:
            from torchdoa.tuning.validation import parse_validate

            cv = grid_search(recs, space, Params(ear_distance_m=D),
                             folds=parse_validate(args.validate, len(recs)))
            idx = cv.best_index("joint_reg", held_out=True)
            rows.append((f"grid, {args.validate} cross-validated "
                         f"({cv.wall_s / res.wall_s:.2f}x the plain grid); value held out",
                         cv.n_evaluated, cv.wall_s, cv.n_evaluated / cv.wall_s,
                         cv.argbest("joint_reg", held_out=True),
                         float(cv.held_out["joint_reg"][idx])))
        pairs = threshold_pairs(space).tolist()
        rng = random.Random(0)
        t = time.perf_counter()
        for _ in range(args.sample):
            lo, hi = rng.choice(pairs)
            p = Params(voice=rng.choice(space.voice), timing=rng.choice(space.timing),
                       frame_s=rng.choice(space.grid("frame_s")), step=rng.choice(space.grid("step")),
                       low=lo, high=hi, ear_distance_m=D)
            Pipeline(p, ds.sample_rate).evaluate(recs)
        per = (time.perf_counter() - t) / args.sample
        rows.append((f"single evaluation, {args.sample} random combinations", args.sample,
                     per * args.sample, 1 / per, None, math.nan))
        print(f"grid per combination {res.wall_s / res.n_evaluated * 1e6:.2f} us, single {per * 1e3:.0f} ms:"
              f" {per / (res.wall_s / res.n_evaluated):.0f}x; single extrapolated to the grid: "
              f"{per * res.n_evaluated / 86400:.0f} days")
    runs = [(n, True) for n in args.tpe_trials] + ([(args.continuous, False)]
                                                   if args.continuous else [])
    for n, on_grid in runs:
        with tempfile.TemporaryDirectory() as tmp:
            r = tpe_search(recs, "joint_reg", space, Params(ear_distance_m=D), n_trials=n,
                           storage=str(Path(tmp) / "s.journal"), study_name=f"bench{n}",
                           on_grid=on_grid)
        kind = f"on the grid, {r.n_framings} framings tried" if on_grid else "continuous"
        rows.append((f"TPE ({kind}), {n} trials", r.n_evaluated, r.wall_s,
                     r.n_evaluated / r.wall_s, r.best_params, r.best_value))
    print("\n| run | evaluated | wall (s) | per second | best joint_reg | best params |")
    print("|---|---|---|---|---|---|")
    for name, n, wall, rate, p, v in rows:
        desc = "" if p is None else (f"{p.voice}, {p.timing}, {p.frame_s:.3f} s, step {p.step:.2f}, "
                                     f"low {p.low:.2f}, high {p.high:.2f}")
        value = "" if math.isnan(v) else f"{v:.4f}"
        print(f"| {name} | {n} | {wall:.1f} | {rate:.3g} | {value} | {desc} |")


if __name__ == "__main__":
    main()
