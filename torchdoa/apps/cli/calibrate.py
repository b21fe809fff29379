"""``torchdoa calibrate``: fit the ear distance D to a split's labels (the paper's way)."""
import json
from pathlib import Path

from ...io.config import save_params
from .parser import load_dataset_arg, resolve_params

NAME = "calibrate"
HELP = "fit the ear distance to labels"
EXAMPLE = "torchdoa calibrate ../shared/data/kemar-dev --write-config my_head.toml"
PARENTS = ("params", "dataset", "json")


def add_arguments(p) -> None:
    p.add_argument("--write-config", type=Path, help="store the parameters with D")


def run(args) -> int:
    from ...experiments.calibration import calibrate_ear_distance
    from ...io.reports import jsonable

    ds = load_dataset_arg(args)
    params = resolve_params(args, ds)
    cal = calibrate_ear_distance(ds.split(args.split), params)
    if args.json:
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
