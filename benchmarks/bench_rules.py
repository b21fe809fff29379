"""Configuration-choice rules side by side, nested, from one cross-validated grid.

    python benchmarks/bench_rules.py --dataset DIR [--space configs/table2.toml]
        [--objective joint_reg] [--min-recall 0.7 --smooth-pairs 2] [--fallback-recall F]

One nested leave-one-recording-out grid (``optimize --method grid --validate loo
--nested``'s, the same counts), then each outer fold's configuration chosen by each
rule: the best inner value (``optimize --rank best``) and the one-standard-error rule
(``--rank one-se``, the default; ``validation.one_se_choice``). Printed per rule: the nested F1
(and its lowest recording), MSE, Eq. 15's joint and Eq. 16's joint_reg, and per
recording F1 / RMSE with the configuration its fold chose. Accuracy only: every figure
is of recordings the choice never saw.
"""
import argparse
import dataclasses
import math
import time

import torch

from torchdoa.config import Params, load_space
from torchdoa.dataset import load_dataset
from torchdoa.io.config import SearchSpace
from torchdoa.tuning.grid import grid_search
from torchdoa.tuning.validation import ROBUST_MIN_RECALL, ROBUST_SMOOTH_PAIRS, parse_validate


def rule_rows(res, objective: str, recs, lam: float) -> dict:
    """The nested estimate of ``res`` for ``objective``: objectives and per recording."""
    n = res.nested(objective, lam)
    f1 = n["f1"].tolist()
    rmse = [math.degrees(math.sqrt(m)) if math.isfinite(m) else math.inf for m in n["mse"].tolist()]
    chosen = []
    for f, c in enumerate(n["choice"].tolist()):
        v, t, fr, s = c
        lo, hi = res.pairs[int(n["pairs"][f])].tolist()
        chosen.append(f"{res.voices[v]} {res.timings[t]} {res.frames[fr]:.2f} s step "
                      f"{res.steps[s]:.2f}, {lo:.1f} < r < {hi:.1f}")
    failed = [recs[i].id for f in n["failed_folds"] for i in res.folds[f]]
    per = list(zip([recs[i].id for i in n["recordings"]], f1, rmse, chosen, strict=True))
    return {"f1": -float(n["classification"]), "mse": float(n["doa"]), "joint": float(n["joint"]),
            "joint_reg": float(n["joint_reg"]), "failed": failed, "per": per}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--space", help="a search space TOML (default: Table 2)")
    ap.add_argument("--objective", default="joint_reg")
    ap.add_argument("--lam", type=float, default=0.5)
    ap.add_argument("--min-recall", type=float, default=ROBUST_MIN_RECALL)
    ap.add_argument("--smooth-pairs", type=int, default=ROBUST_SMOOTH_PAIRS)
    ap.add_argument("--fallback-recall", type=float, default=None,
                    help="as optimize --fallback-recall (with --min-recall above it)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    torch.set_flush_denormal(True)  # as the command line does
    ds = load_dataset(args.dataset)
    recs = ds.split("train")
    space = load_space(args.space) if args.space else SearchSpace()
    base = Params(ear_distance_m=ds.ear_distance_m)
    t0 = time.perf_counter()
    res = grid_search(recs, space, base, args.lam, progress=not args.no_progress,
                      folds=parse_validate("loo", len(recs)), nested=True,
                      min_recall=args.min_recall, smooth_pairs=args.smooth_pairs,
                      fallback_recall=args.fallback_recall)
    wall = time.perf_counter() - t0
    rules = {"best inner value (--rank best)": dataclasses.replace(res, one_se=False),
             "one-standard-error rule (--rank one-se)": dataclasses.replace(res, one_se=True)}
    rows = {name: rule_rows(r, args.objective, recs, args.lam) for name, r in rules.items()}
    fallback = "" if args.fallback_recall is None else f" (falling back to {args.fallback_recall:g})"
    print(f"{ds.name}: nested leave-one-recording-out, {args.objective}, recall floor "
          f"{args.min_recall:g}{fallback}, pairs smoothed over {args.smooth_pairs}; one grid, "
          f"{wall:.0f} s\n")
    print("| rule, nested | F1 (lowest recording) | MSE (rad^2) | joint (Eq. 15) | joint_reg (Eq. 16) |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        low = min(r["per"], key=lambda p: p[1])
        print(f"| {name} | {r['f1']:.3f} ({low[0]} {low[1]:.3f}) | {r['mse']:.4f} | {r['joint']:.4f} "
              f"| {r['joint_reg']:.4f} |")
        if r["failed"]:
            print(f"  ({name}: no admissible configuration without {', '.join(r['failed'])})")
    names = list(rows)
    print("\n| recording | " + " | ".join(f"{n}: F1 / RMSE (deg)" for n in names)
          + " | " + " | ".join(f"{n}: chosen without it" for n in names) + " |")
    print("|---" * (1 + 2 * len(names)) + "|")
    for i, (rid, *_rest) in enumerate(rows[names[0]]["per"]):
        cells = [f"{rows[n]['per'][i][1]:.3f} / {rows[n]['per'][i][2]:.1f}" for n in names]
        chosen = [rows[n]["per"][i][3] for n in names]
        print(f"| {rid} | " + " | ".join(cells + chosen) + " |")


if __name__ == "__main__":
    main()
