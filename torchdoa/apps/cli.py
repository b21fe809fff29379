"""torchdoa: where a talker is, from the two microphones of a robot head.

Evaluate, tune and stream the binaural DOA pipeline of Barot, Mombaur and MacDonald.
Without a dataset argument the commands use the small example dataset in the package.

example:  torchdoa evaluate --config configs/paper_best.toml --calibrate --plot-dir out
"""
import argparse
import json
import os
import sys
from pathlib import Path
from typing import Optional

from ..io.config import Params, params_from_table, params_table, save_params
from ..io.dataset import Dataset, DatasetError, example_path, load_dataset, read_audio, read_labels

PARAM_FLAGS = {
    # flag: (field, type, help)
    "--voice": ("voice", str, "frame selection: srmr, po, po_literal, srmr_causal, learned "
                "or silero"),
    "--timing": ("timing", str, "ITD method: xcorr, cc, phat, scot or phat_beta"),
    "--frame": ("frame_s", float, "frame size in seconds"),
    "--step": ("step", float, "hop as a fraction of the frame"),
    "--low": ("low", float, "low threshold of the ratio"),
    "--high": ("high", float, "high threshold of the ratio"),
    "--ear-distance": ("ear_distance_m", float, "ear distance D in metres"),
    "--head": ("head", str, "head model: woodworth or free_field"),
    "--speed-of-sound": ("c", float, "speed of sound in m/s"),
    "--scot-width": ("scot_width", int, "SCOT smoothing half-width in bins"),
    "--history": ("history_s", float, "window of srmr_causal and learned in seconds"),
    "--selector-model": ("selector_model", str, "learned selector file (default: packaged)"),
}


def param_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("pipeline parameters (override --config)")
    g.add_argument("--config", type=Path, help="parameter TOML, e.g. configs/paper_best.toml")
    for flag, (dest, typ, help_) in PARAM_FLAGS.items():
        g.add_argument(flag, dest=dest, type=typ, help=help_)
    return p


def resolve_params(args, dataset: Optional[Dataset] = None) -> Params:
    """``--config`` file, then the parameter flags; D falls back to the dataset's nominal."""
    data = {}
    if args.config is not None:
        table = params_table(args.config)
        params_from_table(table, args.config)  # the file alone is valid
        data = dict(table)
    for dest, _, _ in PARAM_FLAGS.values():
        v = getattr(args, dest, None)
        if v is not None:
            data[dest] = v
    if "ear_distance_m" not in data and dataset is not None and dataset.ear_distance_m:
        data["ear_distance_m"] = dataset.ear_distance_m
    return Params.from_dict(data)


def _load(path: Optional[Path], resample: Optional[int] = None) -> Dataset:
    if path is None:
        path = example_path()
        print(f"no dataset given: using the example dataset at {path}", file=sys.stderr)
    return load_dataset(path, resample_to=resample)


def cmd_estimate(args) -> int:
    from ..core.pipeline import Pipeline, score_track
    from ..io.dataset import Recording

    audio, rate = read_audio(args.recording, resample_to=args.resample)
    params = resolve_params(args)
    track = Pipeline(params, rate).estimate(audio)
    labels = read_labels(args.labels) if args.labels else None
    out = args.out
    if out is None:
        track.write_csv(sys.stdout)
    else:
        track.write_csv(out)
        print(f"wrote {len(track)} frames to {out}", file=sys.stderr)
    if labels is not None:
        res = score_track(track, Recording(Path(args.recording).stem, audio, rate, labels))
        print(f"f1 {res.f1:.3f}  precision {res.precision:.3f}  recall {res.recall:.3f}  "
              f"mse {res.mse:.4f} rad^2  mae {res.mae_deg:.2f} deg", file=sys.stderr)
    if args.plot:
        from ..io.plots import plot_track

        plot_track(track, args.plot, labels, title=Path(args.recording).name)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def cmd_evaluate(args) -> int:
    from ..core.pipeline import Pipeline
    from ..experiments.calibration import calibrate_ear_distance

    ds = _load(args.dataset, args.resample)
    params = resolve_params(args, ds)
    if args.calibrate:
        cal = calibrate_ear_distance(ds.split("train"), params)
        params = params.replace(ear_distance_m=cal.ear_distance_m)
        print(f"calibrated ear distance on split train: {cal.ear_distance_m:.4f} m "
              f"(+- {cal.std_m:.4f})", file=sys.stderr)
    recs = ds.split(args.split)
    ev = Pipeline(params, ds.sample_rate).evaluate(recs, args.lam)
    if args.json:
        print(json.dumps(ev.to_json()))
    else:
        print(f"dataset {ds.name}, split {args.split}, parameters: {params.to_dict()}")
        print(ev.table())
    if args.plot_dir:
        from ..io.plots import plot_track

        for rec, track in zip(recs, ev.tracks, strict=True):
            path = plot_track(track, Path(args.plot_dir) / f"{rec.id}.png", rec.labels,
                              title=f"{ds.name} {rec.id}")
            print(f"wrote {path}", file=sys.stderr)
    return 0


def cmd_calibrate(args) -> int:
    from ..experiments.calibration import calibrate_ear_distance

    ds = _load(args.dataset, args.resample)
    params = resolve_params(args, ds)
    cal = calibrate_ear_distance(ds.split(args.split), params)
    if args.json:
        from ..io.reports import jsonable

        print(json.dumps(jsonable({"ear_distance_m": cal.ear_distance_m, "std_m": cal.std_m,
                                   "ci95_m": list(cal.ci95_m), "n_frames": cal.n_frames,
                                   "n_rows": cal.n_rows, "timing": params.timing})))
    else:
        print(f"ear distance D = {cal.ear_distance_m:.4f} m +- {cal.std_m:.4f} m "
              f"(95% interval {cal.ci95_m[0]:.4f} .. {cal.ci95_m[1]:.4f}; {cal.n_frames} speech "
              f"frames in {cal.n_rows} labelled turns, timing {params.timing})")
    if args.write_config:
        save_params(params.replace(ear_distance_m=round(cal.ear_distance_m, 5)), args.write_config,
                    f"ear distance calibrated on {ds.name} split {args.split}: "
                    f"{cal.ear_distance_m:.5f} +- {cal.std_m:.5f} m")
        print(f"wrote {args.write_config}")
    return 0


OBJECTIVE_NAMES = ("classification", "doa", "joint", "joint_reg")


def cmd_optimize(args) -> int:
    import time

    from ..core.pipeline import Pipeline
    from ..io.config import SearchSpace, load_space

    ds = _load(args.dataset, args.resample)
    base = resolve_params(args, ds)
    recs = ds.split(args.split)
    space = load_space(args.space) if args.space else SearchSpace()
    t0 = time.perf_counter()
    summary = []
    if args.method == "grid":
        from ..tuning.grid import grid_search

        res = grid_search(recs, space, base, args.lam, progress=not args.no_progress)
        n_eval = res.n_evaluated
        best = res.argbest(args.objective).replace(ear_distance_m=base.ear_distance_m,
                                                   c=base.c, head=base.head)
        for name in OBJECTIVE_NAMES:
            p = res.argbest(name).replace(ear_distance_m=base.ear_distance_m, c=base.c,
                                          head=base.head)
            summary.append((name, p, Pipeline(p, ds.sample_rate).evaluate(recs, args.lam)))
        if args.plots:
            from ..io.plots import plot_grid

            for path in plot_grid(res, args.plots, args.objective):
                print(f"wrote {path}", file=sys.stderr)
    elif args.method == "gradient":
        from ..tuning.gradient import gradient_tune

        res = gradient_tune(recs, base, args.objective, args.steps, args.lr, args.bands,
                            args.lam, args.eval_every, not args.fixed_ear_distance,
                            progress=not args.no_progress)
        n_eval = res.n_evaluated
        best = res.best_params
        summary.append((args.objective, best, Pipeline(best, ds.sample_rate).evaluate(recs, args.lam)))
        print(f"gradient: hard {args.objective} {res.start_value:.4f} at the start, "
              f"{res.best_value:.4f} after {res.n_steps} steps", file=sys.stderr)
    else:
        from ..tuning.tpe import tpe_search

        res = tpe_search(recs, args.objective, space, base, args.lam, args.trials, args.seed,
                         args.storage, args.study, args.batch, progress=not args.no_progress,
                         on_grid=not args.continuous)
        n_eval = res.n_evaluated
        best = res.best_params
        summary.append((args.objective, best, Pipeline(best, ds.sample_rate).evaluate(recs, args.lam)))
        if args.plots:
            from ..io.plots import plot_trials

            for path in plot_trials(res.trials, args.plots, args.objective):
                print(f"wrote {path}", file=sys.stderr)
    wall = time.perf_counter() - t0
    ev = next(e for n, _, e in summary if n == args.objective)
    keys = ("voice", "timing", "frame_s", "step", "low", "high")
    out = {"method": args.method, "objective_name": args.objective,
           "best": {"params": {k: getattr(best, k) for k in keys},
                    "objective": ev.objectives[args.objective],
                    "f1": -ev.objectives["classification"], "mse": ev.objectives["doa"]},
           "n_evaluated": n_eval, "wall_s": wall}
    if args.method == "gradient":
        out["best"]["params"].update(ear_distance_m=best.ear_distance_m,
                                     phat_beta=list(best.phat_beta))
    if args.write_config:
        save_params(best, args.write_config, f"torchdoa optimize --method {args.method} "
                                             f"--objective {args.objective}")
        print(f"wrote {args.write_config}", file=sys.stderr)
    if args.json:
        from ..io.reports import json_number

        out["best"]["objective"] = json_number(out["best"]["objective"])
        out["best"]["mse"] = json_number(out["best"]["mse"])
        print(json.dumps(out))
    else:
        print(f"{args.method} search, {n_eval} evaluated in {wall:.1f} s\n")
        print("| objective | voice | timing | frame (ms) | step | low | high | MSE | F1 | value |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for name, p, e in summary:
            print(f"| {name} | {p.voice} | {p.timing} | {p.frame_s * 1000:.0f} | {p.step:.2f} | "
                  f"{p.low:.2f} | {p.high:.2f} | {e.objectives['doa']:.3f} | "
                  f"{-e.objectives['classification']:.3f} | {e.objectives[name]:.4f} |")
    return 0


def cmd_export(args) -> int:
    from ..core.streaming import save_stream

    params = resolve_params(args)
    path = save_stream(params, args.output, args.sample_rate, args.format)
    print(f"wrote {args.format} streaming module to {path} ({params.to_dict()}, "
          f"{args.sample_rate} Hz)", file=sys.stderr)
    return 0


def cmd_listen(args) -> int:
    from ..core.streaming import StreamingDOA
    from .live import listen

    if args.realtime and args.file is None:
        raise ValueError("--realtime replays a file: give --file REC")
    device = int(args.device) if args.device is not None and args.device.isdigit() else args.device
    module = StreamingDOA(resolve_params(args), args.sample_rate)
    stats = listen(module, device=device, file=args.file, realtime=args.realtime,
                   jsonl=args.jsonl, duration_s=args.duration)
    print(f"stopped after {stats.samples / args.sample_rate:.2f} s of audio: {stats.frames} "
          f"frames, {stats.good} good, {stats.dropped} blocks dropped", file=sys.stderr)
    return 0


def _number_list(text: str, flag: str) -> list:
    """The numbers of a comma-separated flag such as ``--frames 0.35,0.45``."""
    try:
        values = [float(f) for f in text.split(",") if f.strip()]
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated numbers, got {text!r}") from None
    if not values:
        raise ValueError(f"{flag} is empty")
    return values


def cmd_latency(args) -> int:
    import torch

    from ..experiments.latency import LATENCY_HEADER, latency_table

    ds = _load(args.dataset, args.resample)
    base = resolve_params(args, ds)
    frames = _number_list(args.frames, "--frames")
    torch.set_num_threads(args.threads)
    rows = latency_table(ds.split(args.split), base, frames, args.chunk, args.tolerance,
                         progress=lambda msg: print(msg, file=sys.stderr),
                         held_out=args.held_out)
    if args.json:
        print(json.dumps({"chunk_s": args.chunk, "tolerance_deg": args.tolerance,
                          "rows": [_jsonable(vars(r)) for r in rows]}))
    else:
        print(f"dataset {ds.name}, split {args.split}, {args.chunk * 1e3:g} ms chunks, "
              f"DOA within {args.tolerance:g} deg, TorchScript, {args.threads} thread(s)")
        print(LATENCY_HEADER)
        print("\n".join(r.markdown() for r in rows))
        for r in rows:
            if r.thresholds:
                ids = [rec.id for rec in ds.split(args.split)]
                print(f"held-out thresholds at {r.frame_s:.2f} s: {r.thresholds_text(ids)}")
    if args.plot:
        from ..io.plots import plot_latency

        print(f"wrote {plot_latency(rows, args.plot)}", file=sys.stderr)
    return 0


def _jsonable(d):
    from ..io.reports import jsonable

    return jsonable(d)


def cmd_train_selector(args) -> int:
    from ..selectors.learned import save_selector
    from ..tuning.selector_training import selector_dataset, train_selector

    ds = _load(args.dataset, args.resample)
    base = resolve_params(args, ds)
    recs = ds.split(args.split)
    frames = _number_list(args.frames, "--frames")
    steps = _number_list(args.steps, "--steps")
    parts = [selector_dataset(recs, base.replace(step=st), frames, args.tolerance,
                              progress=not args.no_progress) for st in steps]
    import torch

    x = torch.cat([d.features for d in parts])
    y = torch.cat([d.targets for d in parts])
    sel = train_selector(x, y, epochs=args.epochs, seed=args.seed)
    meta = {"dataset": ds.name, "split": args.split, "frames_s": frames, "steps": steps,
            "tolerance_deg": args.tolerance, "epochs": args.epochs, "seed": args.seed,
            "history_s": base.history_s, "timing": base.timing, "n_frames": int(y.numel()),
            "positive_fraction": float(y.mean())}
    save_selector(sel, args.output, meta)
    n_params = sum(p.numel() for p in sel.net.parameters())
    print(f"wrote {args.output}: {n_params} parameters, trained on {y.numel()} frames "
          f"({float(y.mean()):.1%} good)", file=sys.stderr)
    return 0


def cmd_compare(args) -> int:
    from ..experiments.compare import COMPARE_HEADER, compare_selectors, rows_to_json

    ds = _load(args.dataset, args.resample)
    base = resolve_params(args, ds)
    recs = ds.split(args.split)
    frames = _number_list(args.frames, "--frames")
    selectors = [s.strip() for s in args.selectors.split(",")]
    reference = None
    if args.reference:
        table = params_table(args.reference)
        reference = params_from_table(table, args.reference)
        if "ear_distance_m" not in table:
            reference = reference.replace(ear_distance_m=base.ear_distance_m)
    say = None if args.no_progress else (lambda m: print(m, file=sys.stderr))
    rows = compare_selectors(recs, base, selectors, frames, args.objective, args.lam,
                             args.tolerance, selector_epochs=args.epochs,
                             selector_tolerance_deg=args.selector_tolerance,
                             fit_probability_thresholds=args.fit_probability_thresholds,
                             reference=reference if reference is not None else True,
                             progress=say)
    if args.json:
        print(json.dumps({"rows": rows_to_json(rows)}))
    else:
        print(COMPARE_HEADER)
        for r in rows:
            print(r.markdown())
    if args.plot:
        from ..io.plots import plot_compare

        print(f"wrote {plot_compare(rows, args.plot)}", file=sys.stderr)
    return 0


# The one example command each subcommand's help ends with.
EXAMPLES = {
    "estimate": "torchdoa estimate REC.flac --labels REC.csv --out track.csv --plot track.png",
    "evaluate": "torchdoa evaluate ../shared/data/kemar-dev --config configs/paper_best.toml --json",
    "calibrate": "torchdoa calibrate ../shared/data/kemar-dev --write-config my_head.toml",
    "optimize": "torchdoa optimize ../shared/data/kemar-dev --method tpe --write-config tuned.toml",
    "train-selector": "torchdoa train-selector ../shared/data/kemar-dev -o selector.pt",
    "compare": "torchdoa compare ../shared/data/kemar-dev --frames 0.2,0.34 --plot compare.png",
    "export": "torchdoa export --config configs/paper_best.toml -o doa.ts",
    "listen": "torchdoa listen --file REC.flac --realtime --jsonl",
    "latency": "torchdoa latency ../shared/data/kemar-dev --held-out --plot fig18.png",
}


def _command(sub, name: str, parents, **kw) -> argparse.ArgumentParser:
    """A subcommand with the shared ``parents`` arguments and its example."""
    return sub.add_parser(name, parents=parents, epilog=f"example:  {EXAMPLES[name]}",
                          formatter_class=argparse.RawDescriptionHelpFormatter, **kw)


def dataset_parser() -> argparse.ArgumentParser:
    """The arguments of every command that reads a dataset."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("dataset", type=Path, nargs="?", help="dataset folder (default: the example)")
    p.add_argument("--split", default="train", choices=["train", "test", "all"])
    p.add_argument("--resample", type=int, help="resample the dataset to this rate")
    return p


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("torchdoa")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    common = param_parser()
    data = dataset_parser()
    parser = argparse.ArgumentParser(prog="torchdoa", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"torchdoa {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = _command(sub, "estimate", [common], help="per-frame DOA track of a recording")
    p.add_argument("recording", type=Path)
    p.add_argument("--labels", type=Path, help="label CSV: score the track, draw the truth")
    p.add_argument("--out", type=Path, help="track CSV (default: standard output)")
    p.add_argument("--plot", type=Path, help="PNG like the paper's Fig. 14")
    p.add_argument("--resample", type=int, help="resample the recording to this rate")
    p.set_defaults(func=cmd_estimate)

    p = _command(sub, "evaluate", [common, data], help="metrics and objectives of a dataset")
    p.add_argument("--lambda", dest="lam", type=float, default=0.5)
    p.add_argument("--calibrate", action="store_true",
                   help="calibrate the ear distance on split train first")
    p.add_argument("--json", action="store_true", help="one JSON object on standard output")
    p.add_argument("--plot-dir", type=Path, help="write a track plot per recording")
    p.set_defaults(func=cmd_evaluate)

    p = _command(sub, "calibrate", [common, data], help="fit the ear distance to labels")
    p.add_argument("--write-config", type=Path, help="store the parameters with D")
    p.add_argument("--json", action="store_true", help="one JSON object on standard output")
    p.set_defaults(func=cmd_calibrate)

    p = _command(sub, "optimize", [common, data], help="grid or TPE search over Table 2, or gradient tuning")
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
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", type=Path, help="folder for PNG figures like the paper's Fig. 7-13")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_optimize)

    p = _command(sub, "train-selector", [common, data], help="train the learned frame selector")
    p.add_argument("-o", "--output", type=Path, required=True, help="model file, e.g. selector.pt")
    p.add_argument("--frames", default="0.1,0.15,0.2,0.34", help="frame sizes in s")
    p.add_argument("--steps", default="0.5", help="step sizes to train on")
    p.add_argument("--tolerance", type=float, default=5.0,
                   help="a frame's DOA is good within this many degrees")
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train_selector)

    p = _command(sub, "compare", [common, data], help="frame selectors side by side, leave-one-recording-out")
    p.add_argument("--selectors", default="srmr,po,srmr_causal,silero,learned")
    p.add_argument("--frames", default="0.1,0.15,0.2,0.34", help="frame sizes in s")
    p.add_argument("--objective", choices=list(OBJECTIVE_NAMES), default="joint",
                   help="what the thresholds are fitted for on each fold")
    p.add_argument("--lambda", dest="lam", type=float, default=0.5)
    p.add_argument("--reference", type=Path,
                   help="config of the reference row (default: the paper's Table 5)")
    p.add_argument("--tolerance", type=float, default=20.0,
                   help="latency: a DOA within this many degrees counts")
    p.add_argument("--selector-tolerance", type=float, default=5.0,
                   help="learned selector: a frame's DOA is good within this many degrees")
    p.add_argument("--epochs", type=int, default=200, help="learned selector training epochs")
    p.add_argument("--fit-probability-thresholds", action="store_true",
                   help="fit silero's and the learned selector's thresholds too (nested)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", type=Path, help="PNG of F1, MSE and latency per frame size")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_compare)

    p = _command(sub, "export", [common], help="write the streaming module to one file")
    p.add_argument("-o", "--output", type=Path, required=True, help="e.g. doa.ts or doa.pt2")
    p.add_argument("--format", choices=["torchscript", "pt2"], default="torchscript")
    p.add_argument("--sample-rate", type=int, default=16000)
    p.set_defaults(func=cmd_export)

    p = _command(sub, "listen", [common], help="live DOA from a 2-channel input")
    p.add_argument("--device", help="input device name or index (default: the system's)")
    p.add_argument("--file", type=Path, help="replay a recording through the same loop")
    p.add_argument("--realtime", action="store_true", help="replay --file at real-time pace")
    p.add_argument("--jsonl", action="store_true", help="one JSON object per good frame")
    p.add_argument("--duration", type=float, help="stop after this many seconds of audio")
    p.add_argument("--sample-rate", type=int, default=16000)
    p.set_defaults(func=cmd_listen)

    p = _command(sub, "latency", [common, data],
                 help="onset-to-DOA latency by streaming (the paper's Fig. 18)")
    p.add_argument("--frames", default="0.35,0.45,0.6", help="frame sizes in s, comma-separated")
    p.add_argument("--chunk", type=float, default=0.01, help="chunk length in s")
    p.add_argument("--tolerance", type=float, default=20.0, help="DOA tolerance in degrees")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the robot's budget)")
    p.add_argument("--held-out", action="store_true",
                   help="stream each recording with the thresholds fitted (objective joint) "
                        "on the other recordings at each frame size")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", type=Path, help="PNG like the paper's Fig. 18")
    p.set_defaults(func=cmd_latency)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import torch

    # Denormal floats (near-silent frames) slow the FFT work several-fold; flushing
    # them to zero changes nothing measurable, and every command does the same.
    torch.set_flush_denormal(True)
    try:
        return args.func(args)
    except (DatasetError, ValueError) as exc:
        print(f"torchdoa {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`| head`): end quietly, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
