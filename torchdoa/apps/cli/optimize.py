"""``torchdoa optimize``: the grid or TPE search over Table 2, or gradient tuning."""
import json
import sys
import time
from pathlib import Path

from ...io.config import save_params
from .parser import OBJECTIVE_NAMES, load_dataset_arg, resolve_params

NAME = "optimize"
HELP = "grid or TPE search over Table 2, or gradient tuning"
EXAMPLE = "torchdoa optimize ../shared/data/kemar-dev --method tpe --write-config tuned.toml"
PARENTS = ("params", "dataset", "json", "progress")
KEYS = ("voice", "timing", "frame_s", "step", "low", "high")


def add_arguments(p) -> None:
    p.add_argument("--method", choices=["grid", "tpe", "gradient"], default="tpe")
    p.add_argument("--objective", choices=list(OBJECTIVE_NAMES), default="joint_reg")
    p.add_argument("--lambda", dest="lam", type=float, default=0.5)
    p.add_argument("--space", type=Path, help="search space TOML (default configs/table2.toml's)")
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--storage", help="optuna storage URL or journal file (default STUDY.journal)")
    p.add_argument("--study", default="torchdoa", help="study name")
    p.add_argument("--batch", type=int, default=4, help="TPE trials asked together")
    p.add_argument("--continuous", action="store_true",
                   help="TPE: frame and step continuous (default: on the grid's 0.05 values, "
                        "which lets trials share features)")
    p.add_argument("--steps", type=int, default=300, help="gradient: optimizer steps")
    p.add_argument("--lr", type=float, default=0.05, help="gradient: Adam learning rate")
    p.add_argument("--bands", type=int, default=16, help="gradient: GCC weighting bands")
    p.add_argument("--eval-every", type=int, default=25,
                   help="gradient: steps between hard evaluations")
    p.add_argument("--fixed-ear-distance", action="store_true",
                   help="gradient: hold D fixed as the other methods do")
    p.add_argument("--write-config", type=Path, help="store the best parameters as TOML")
    p.add_argument("--plots", type=Path, help="folder for PNG figures like the paper's Fig. 7-13")


def _grid(args, recs, space, base):
    """The grid's best per objective: ``(best, n_evaluated, [(objective, params)])``."""
    from ...tuning.grid import grid_search

    res = grid_search(recs, space, base, args.lam, progress=not args.no_progress)
    head = {"ear_distance_m": base.ear_distance_m, "c": base.c, "head": base.head}
    bests = [(name, res.argbest(name).replace(**head)) for name in OBJECTIVE_NAMES]
    if args.plots:
        from ...io.plots import plot_grid

        for path in plot_grid(res, args.plots, args.objective):
            print(f"wrote {path}", file=sys.stderr)
    return dict(bests)[args.objective], res.n_evaluated, bests


def _gradient(args, recs, space, base):
    from ...tuning.gradient import gradient_tune

    res = gradient_tune(recs, base, args.objective, args.steps, args.lr, args.bands, args.lam,
                        args.eval_every, not args.fixed_ear_distance,
                        progress=not args.no_progress)
    print(f"gradient: hard {args.objective} {res.start_value:.4f} at the start, "
          f"{res.best_value:.4f} after {res.n_steps} steps", file=sys.stderr)
    return res.best_params, res.n_evaluated, [(args.objective, res.best_params)]


def _tpe(args, recs, space, base):
    from ...tuning.tpe import tpe_search

    res = tpe_search(recs, args.objective, space, base, args.lam, args.trials, args.seed,
                     args.storage, args.study, args.batch, progress=not args.no_progress,
                     on_grid=not args.continuous)
    if args.plots:
        from ...io.plots import plot_trials

        for path in plot_trials(res.trials, args.plots, args.objective):
            print(f"wrote {path}", file=sys.stderr)
    return res.best_params, res.n_evaluated, [(args.objective, res.best_params)]


def run(args) -> int:
    from ...core.pipeline import Pipeline
    from ...io.config import SearchSpace, load_space

    ds = load_dataset_arg(args)
    base = resolve_params(args, ds)
    recs = ds.split(args.split)
    space = load_space(args.space) if args.space else SearchSpace()
    t0 = time.perf_counter()
    search = {"grid": _grid, "gradient": _gradient, "tpe": _tpe}[args.method]
    best, n_eval, bests = search(args, recs, space, base)
    summary = [(name, p, Pipeline(p, ds.sample_rate).evaluate(recs, args.lam))
               for name, p in bests]
    wall = time.perf_counter() - t0
    if args.write_config:
        save_params(best, args.write_config, f"torchdoa optimize --method {args.method} "
                                             f"--objective {args.objective}")
        print(f"wrote {args.write_config}", file=sys.stderr)
    if args.json:
        print(json.dumps(_json(args, best, summary, n_eval, wall)))
    else:
        print(f"{args.method} search, {n_eval} evaluated in {wall:.1f} s\n")
        print(_table(summary))
    return 0


def _json(args, best, summary, n_eval: int, wall: float) -> dict:
    from ...io.reports import json_number

    ev = next(e for n, _, e in summary if n == args.objective)
    params = {k: getattr(best, k) for k in KEYS}
    if args.method == "gradient":
        params.update(ear_distance_m=best.ear_distance_m, phat_beta=list(best.phat_beta))
    return {"method": args.method, "objective_name": args.objective,
            "best": {"params": params, "objective": json_number(ev.objectives[args.objective]),
                     "f1": -ev.objectives["classification"],
                     "mse": json_number(ev.objectives["doa"])},
            "n_evaluated": n_eval, "wall_s": wall}


def _table(summary) -> str:
    lines = ["| objective | voice | timing | frame (ms) | step | low | high | MSE | F1 | value |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, p, e in summary:
        lines.append(f"| {name} | {p.voice} | {p.timing} | {p.frame_s * 1000:.0f} | "
                     f"{p.step:.2f} | {p.low:.2f} | {p.high:.2f} | {e.objectives['doa']:.3f} | "
                     f"{-e.objectives['classification']:.3f} | {e.objectives[name]:.4f} |")
    return "\n".join(lines)
