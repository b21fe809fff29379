"""Gradient tuning against TPE on kemar-dev: the best hard objective reached against
the number of full-dataset evaluations (issue 6).

A gradient step is one evaluation of the soft pipeline over the whole split (forward
and backward), a hard check every ``--eval-every`` steps is one more; a TPE trial is one
evaluation of the hard pipeline. Both start from nothing but their own rules: gradient
tuning from ``configs/paper_best.toml`` (its voice, frame and step held), TPE from its
priors over Table 2.

    python benchmarks/bench_learn.py [--steps 300] [--trials 150] [--plot FIG.png]
"""
import argparse
import tempfile
import time
from pathlib import Path

import torch

from torchdoa.config import load_params
from torchdoa.dataset import load_dataset
from torchdoa.learn import gradient_tune
from torchdoa.search import tpe_search

ROOT = Path(__file__).resolve().parents[1]
KEMAR = ROOT.parent / "shared" / "data" / "kemar-dev"
MARKS = (1, 10, 25, 50, 100, 150, 200, 300, 500, 1000)


def best_after(history, n):
    """Best value among the first ``n`` evaluations of ``[(evaluations, best)]``."""
    vals = [v for e, v in history if e <= n]
    return vals[-1] if vals else float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, default=KEMAR)
    ap.add_argument("--objective", default="joint_reg")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--trials", type=int, default=150)
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--tpe-on-grid", action="store_true",
                    help="TPE with frame and step on the grid's values (default: continuous)")
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    ds = load_dataset(args.dataset)
    recs = ds.split("train")
    start = load_params(ROOT / "configs" / "paper_best.toml").replace(
        ear_distance_m=ds.ear_distance_m)

    runs = {}
    for name, free_d in (("gradient", True), ("gradient, D fixed", False)):
        res = gradient_tune(recs, start, args.objective, args.steps, eval_every=10,
                            tune_ear_distance=free_d, progress=False)
        runs[name] = (res.history, res.wall_s, res.best_params)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tpe = tpe_search(recs, args.objective, base=start, n_trials=args.trials, seed=0,
                         storage=str(Path(tmp) / "tpe.journal"), progress=False,
                         on_grid=args.tpe_on_grid)
    values = [t.value for t in sorted(tpe.trials, key=lambda t: t.number)]
    hist, best = [], float("inf")
    for i, v in enumerate(values, 1):
        best = min(best, v)
        hist.append((i, best))
    runs["tpe"] = (hist, time.perf_counter() - t0, tpe.best_params)

    marks = [m for m in MARKS if any(m <= h[-1][0] for h, _, _ in runs.values())]
    print(f"best hard {args.objective} on {ds.name} (split train) after N full-dataset "
          f"evaluations\n")
    print("| method | " + " | ".join(f"N={m}" for m in marks) + " | evaluations | wall (s) |")
    print("|---|" + "---|" * (len(marks) + 2))
    for name, (hist, wall, _) in runs.items():
        cells = " | ".join(f"{best_after(hist, m):.4f}" if m <= hist[-1][0] else "-"
                           for m in marks)
        print(f"| {name} | {cells} | {hist[-1][0]} | {wall:.0f} |")
    print()
    for name, (_, _, p) in runs.items():
        beta = f", phat_beta {[round(b, 2) for b in p.phat_beta]}" if p.phat_beta else ""
        print(f"{name}: {p.voice}, {p.timing}, frame {p.frame_s:.3f}, step {p.step:.2f}, "
              f"low {p.low:.3f}, high {p.high:.3f}, D {p.ear_distance_m:.4f}{beta}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for name, (hist, _, _) in runs.items():
            ax.step([e for e, _ in hist], [v for _, v in hist], where="post", label=name)
        ax.set_xscale("log")
        ax.set_xlabel("full-dataset evaluations")
        ax.set_ylabel(f"best hard {args.objective}")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=100)
        print(f"\nwrote {args.plot}")


if __name__ == "__main__":
    main()
