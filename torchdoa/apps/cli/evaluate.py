"""``torchdoa evaluate``: the metrics and objectives of a dataset split."""
import json
import sys
from pathlib import Path

from .parser import load_dataset_arg, resolve_params

NAME = "evaluate"
HELP = "metrics and objectives of a dataset"
EXAMPLE = "torchdoa evaluate ../shared/data/kemar-dev --config configs/paper_best.toml --json"
PARENTS = ("params", "dataset", "json")


def add_arguments(p) -> None:
    p.add_argument("--lambda", dest="lam", type=float, default=0.5)
    p.add_argument("--calibrate", action="store_true",
                   help="calibrate the ear distance on split train first")
    p.add_argument("--plot-dir", type=Path, help="write a track plot per recording")


def run(args) -> int:
    from ...core.pipeline import Pipeline
    from ...experiments.calibration import calibrate_ear_distance

    ds = load_dataset_arg(args)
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
        from ...io.plots import plot_track

        for rec, track in zip(recs, ev.tracks, strict=True):
            path = plot_track(track, Path(args.plot_dir) / f"{rec.id}.png", rec.labels,
                              title=f"{ds.name} {rec.id}")
            print(f"wrote {path}", file=sys.stderr)
    return 0
