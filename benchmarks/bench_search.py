"""The full Table 2 grid (joint_reg) and TPE on kemar-dev's train split.

    python benchmarks/bench_search.py [--dataset ...] [--tpe-trials 1000 5000] [--sample 200]
        [--validate loo [--fallback]] [--storages 300] [--smoothing]

With ``--validate`` the grid runs again with that cross-validation (the same
features, thresholds fitted per fold from the counts), once as the function's plain
argmin and once under ``optimize``'s default rule (recall floor, smoothed pairs, the
one-standard-error ranking): each row gives its time and its ratio to the plain
grid's, and the held-out joint_reg of the configuration it ranks first; TPE likewise
(each trial's value held out).

``--smoothing``: the threshold pairs' smoothing of one nested fold batch of the Table 2
grid (``--smooth-pairs 2``: 7 folds x 171 configurations of a frame size x 7556 pairs),
``validation.smooth_objective`` (a sparse sum) against the gather of every pair's
neighbour values it replaced, side by side, and whether the two agree.

``--storages N``: TPE's own cost per trial on a journal file, SQLite and PostgreSQL
(a throwaway local server), side by side: N trials of a one-framing space, so after
the first batch a trial's value costs two ``searchsorted`` per recording and the rest
is optuna's sampler and the storage.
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
    ap.add_argument("--fallback", action="store_true",
                    help="with --validate: also the cross-validated grid under a recall floor of "
                         "0.8 falling back to 0.7 (optimize --min-recall 0.8 --fallback-recall 0.7)")
    ap.add_argument("--storages", type=int, default=0,
                    help="TPE's overhead per trial on journal, SQLite and PostgreSQL, N trials")
    ap.add_argument("--continuous", type=int, default=0,
                    help="also this many TPE trials with continuous frame and step")
    ap.add_argument("--smoothing", action="store_true",
                    help="only the threshold pairs' smoothing, sparse against the gather")
    args = ap.parse_args()
    torch.set_num_threads(2)
    if args.smoothing:
        smoothing_rows()
        return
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
            from torchdoa.tuning.validation import ROBUST_MIN_RECALL, ROBUST_SMOOTH_PAIRS, parse_validate

            rules = [("", {}),
                     # what `optimize --method grid` runs by default: the recall floor, the
                     # pairs' smoothing and the one-standard-error ranking
                     (f", optimize's default rule (recall floor {ROBUST_MIN_RECALL:g}, pairs "
                      f"smoothed over {ROBUST_SMOOTH_PAIRS}, --rank one-se)",
                      dict(min_recall=ROBUST_MIN_RECALL, smooth_pairs=ROBUST_SMOOTH_PAIRS, one_se=True))]
            if args.fallback:
                # the recall floor with its fallback: the folds' fits scored twice
                rules.append((", recall floor 0.8 falling back to 0.7",
                              dict(min_recall=0.8, fallback_recall=0.7, smooth_pairs=2)))
            for label, rule in rules:
                cv = grid_search(recs, space, Params(ear_distance_m=D),
                                 folds=parse_validate(args.validate, len(recs)), **rule)
                idx = cv.best_index("joint_reg", held_out=True)
                rows.append((f"grid, {args.validate} cross-validated{label} "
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
    runs = [(n, True, None, {}) for n in args.tpe_trials] + ([(args.continuous, False, None, {})]
                                                             if args.continuous else [])
    if args.validate and args.tpe_trials:
        from torchdoa.tuning.validation import (
            ROBUST_MIN_RECALL,
            ROBUST_SMOOTH_PAIRS,
            parse_validate,
        )

        folds = parse_validate(args.validate, len(recs))
        runs.append((args.tpe_trials[0], True, folds, {}))
        # what `optimize --method tpe --validate` runs by default: the grid's rule
        runs.append((args.tpe_trials[0], True, folds,
                     dict(min_recall=ROBUST_MIN_RECALL, smooth_pairs=ROBUST_SMOOTH_PAIRS, one_se=True)))
    for n, on_grid, folds, rule in runs:
        with tempfile.TemporaryDirectory() as tmp:
            r = tpe_search(recs, "joint_reg", space, Params(ear_distance_m=D), n_trials=n,
                           storage=str(Path(tmp) / "s.journal"), study_name=f"bench{n}",
                           on_grid=on_grid, folds=folds, **rule)
        kind = f"on the grid, {r.n_framings} framings tried" if on_grid else "continuous"
        if folds:
            kind += f", {args.validate} cross-validated"
            if rule:
                kind += (f", optimize's default rule (recall floor {rule['min_recall']:g}, pairs "
                         f"smoothed over {rule['smooth_pairs']}, --rank one-se)")
            kind += "; value held out"
        rows.append((f"TPE ({kind}), {n} trials", r.n_evaluated, r.wall_s,
                     r.n_evaluated / r.wall_s, r.best_params, r.best_value))
    if args.storages:
        storage_rows(recs, D, args.storages)
    print("\n| run | evaluated | wall (s) | per second | best joint_reg | best params |")
    print("|---|---|---|---|---|---|")
    for name, n, wall, rate, p, v in rows:
        desc = "" if p is None else (f"{p.voice}, {p.timing}, {p.frame_s:.3f} s, step {p.step:.2f}, "
                                     f"low {p.low:.2f}, high {p.high:.2f}")
        value = "" if math.isnan(v) else f"{v:.4f}"
        print(f"| {name} | {n} | {wall:.1f} | {rate:.3g} | {value} | {desc} |")


def smoothing_rows(radius: int = 2, repeats: int = 3) -> None:
    from torchdoa.tuning.validation import pair_neighbours, smooth_objective

    pairs = threshold_pairs(SearchSpace())
    nb = pair_neighbours(pairs, radius)
    gen = torch.Generator().manual_seed(0)
    values = torch.rand(7, 3 * 3 * 19, pairs.size(0), generator=gen, dtype=torch.float64)
    values[values < 0.05] = math.inf  # pairs below a floor

    def gather(v, nb):
        valid = nb >= 0
        g = v[..., nb.clamp(min=0)]
        return torch.where(valid, g, torch.zeros_like(g)).sum(-1) / valid.sum(-1).to(v.dtype)

    times = {}
    out = {}
    for name, fn in (("gather (before)", gather), ("smooth_objective (sparse sum)", smooth_objective)):
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            out[name] = fn(values, nb)
            best = min(best, time.perf_counter() - t0)
        times[name] = best
    a, b = out.values()
    same_inf = torch.equal(torch.isinf(a), torch.isinf(b))
    fin = torch.isfinite(a)
    print(f"\nsmoothing of {tuple(values.shape)} values, radius {radius} ({nb.size(1)} neighbours), "
          f"best of {repeats}\n\n| method | s per call | ratio |\n|---|---|---|")
    base = times["gather (before)"]
    for name, t in times.items():
        print(f"| {name} | {t:.3f} | {base / t:.1f}x |")
    same_pick = torch.equal(a.argmin(-1), b.argmin(-1))
    print(f"\nsame +inf pairs: {same_inf}; largest difference elsewhere "
          f"{float((a[fin] - b[fin]).abs().max()):.1e}; same argmin: {same_pick}")


def storage_rows(recs, D: float, n: int) -> None:
    """TPE's cost per trial on each storage, the one framing's features subtracted."""
    from torchdoa.tuning.storage import local_postgres

    space = SearchSpace(voice=("srmr",), timing=("phat",), frame_s=(0.35, 0.35, 0.05),
                        step=(0.9, 0.9, 0.05))
    base = Params(ear_distance_m=D)

    def run(url: str, trials: int, name: str) -> float:
        return tpe_search(recs, "joint_reg", space, base, n_trials=trials, storage=url,
                          study_name=name, progress=False).wall_s

    with tempfile.TemporaryDirectory() as tmp:
        # One batch: the framing's features and the study's creation, the fixed cost.
        first = run(str(Path(tmp) / "first.journal"), 4, "first")
        walls = {"journal file": run(str(Path(tmp) / "s.journal"), n, "s"),
                 "SQLite": run(f"sqlite:///{tmp}/s.db", n, "s")}
        try:
            with local_postgres() as url:
                walls["PostgreSQL (local, unix socket)"] = run(url, n, "s")
        except FileNotFoundError as exc:
            print(f"PostgreSQL skipped: {exc}")
    base_ms = (walls["journal file"] - first) / (n - 4) * 1e3
    print(f"\nTPE's own cost per trial, {n} trials, one framing ({first:.1f} s for its "
          f"features and the first batch, subtracted)")
    print("| storage | wall (s) | per trial (ms) | vs journal |\n|---|---|---|---|")
    for name, wall in walls.items():
        per = (wall - first) / (n - 4) * 1e3
        print(f"| {name} | {wall:.1f} | {per:.1f} | {per / base_ms:.2f}x |")


if __name__ == "__main__":
    main()
