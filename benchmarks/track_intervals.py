"""Track figures over many simulated sets, with intervals that resample the scenes.

The head-turn figures of issue 17 (front-back after the turn, coverage, false share)
are sigma-weighted means over a few dozen scenes, and a handful of scenes carry most of
the front-back share. This prints, for each run, the weighted mean over every scene of
the sets pooled with a 95 % percentile bootstrap interval over the scenes
(``torchdoa.functional.metrics.recording_bootstrap``), the mean of the sets' own
figures as the tables of ``benchmarks/README.md`` give them, and the scenes above a
threshold; with ``--baseline RUN``, each other run's difference to it, paired by scene;
with ``--separation DEG``, the front-back figures again for the scenes whose first turn
put the talker's reading and its mirror's less than DEG apart and for the others
(``turn_separation_deg``), which says how much of the share is the turns' own limit.

The runs are ``torchdoa evaluate SET --config CONFIG --track --json`` outputs, one per
set; the scenes' weights come from each set's ``dataset.json``.

    for s in FB300 ... FB309; do torchdoa evaluate $s --config configs/robot_noise.toml \\
        --track --json > rn_$s.json; done
    python benchmarks/track_intervals.py FB300 ... FB309 --run robot_noise 'rn_{set}.json' \\
        [--run snr 'snr_{set}.json' --baseline robot_noise] [--separation 20] \\
        [--run closed_loop 'rn_FBC{number}.json']   # the same scenes, another set's name
"""
import argparse
import functools
import json
import math
import re
from pathlib import Path

import torch

from torchdoa.functional.metrics import recording_bootstrap

METRICS = ("front_back_resolved", "coverage", "false_track_frac", "front_back_unasked")
FRONT_BACK = ("front_back_resolved", "front_back_unasked")


def run_file(pattern: str, d: Path) -> str:
    """``pattern`` for the set directory ``d``: ``{set}`` its name, ``{number}`` the digits
    its name ends in (``FB300`` -> ``300``), so that a run over other sets of the same
    scenes (``FBC300``, rendered with ``simulate --follow-turns``) pairs with ``FB300``'s."""
    return pattern.format(set=d.name, number=re.search(r"\d*$", d.name).group())


@functools.cache
def read_json(path: str) -> dict:
    """A JSON file's contents, read once however many runs and figures ask for it."""
    return json.loads(Path(path).read_text())


def scene_figures(sets, pattern: str, metric: str):
    """``(values, weights, names)`` of ``metric`` over every scene of ``sets`` (directories),
    read from ``pattern`` (:func:`run_file`)."""
    values, weights, names = [], [], []
    for d in sets:
        meta = read_json(str(d / "dataset.json"))
        weight = {r["id"]: float(r.get("weight", 1.0)) for r in meta["recordings"]}
        run = read_json(run_file(pattern, d))
        for rec in run["recordings"]:
            if "track" not in rec:
                raise SystemExit(f"{run_file(pattern, d)}: no track figures "
                                 "(evaluate ... --track --json)")
            if metric not in rec["track"]:
                raise SystemExit(f"{run_file(pattern, d)}: no {metric} (an older evaluate's JSON)")
            v = rec["track"][metric]
            values.append(float(v) if not isinstance(v, str) else math.nan)
            weights.append(weight[rec["id"]])
            names.append(f"{d.name}/{rec['id']}")
    return torch.tensor(values, dtype=torch.float64), torch.tensor(weights, dtype=torch.float64), names


def set_mean(sets, pattern: str, metric: str) -> float:
    """The mean over the sets of each set's own sigma-weighted figure (its JSON's ``track``)."""
    out = []
    for d in sets:
        v = read_json(run_file(pattern, d))["track"][metric]
        if not isinstance(v, str) and math.isfinite(v):
            out.append(v)
    return sum(out) / len(out) if out else math.nan


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sets", nargs="+", type=Path, help="the simulated sets (dataset directories)")
    ap.add_argument("--run", nargs=2, action="append", metavar=("NAME", "PATTERN"), required=True,
                    help="a run's name and its evaluate JSONs, {set} for the set's directory name and "
                         "{number} for the digits it ends in")
    ap.add_argument("--baseline", help="a --run NAME: the others' differences to it, paired by scene")
    ap.add_argument("--metric", action="append", choices=METRICS, help=f"default: all of {METRICS}")
    ap.add_argument("--above", type=float, default=0.02,
                    help="list the scenes whose front-back share is above this")
    ap.add_argument("--separation", type=float, metavar="DEG",
                    help="the front-back figures again for the scenes whose first turn separated "
                         "the talker's reading from its mirror's by less than DEG, and for the rest")
    ap.add_argument("--draws", type=int, default=4000)
    args = ap.parse_args()
    for d in args.sets:
        if not (d / "dataset.json").is_file():
            ap.error(f"{d}: not a dataset directory (no dataset.json)")
    runs = dict(args.run)
    if len(runs) != len(args.run):
        ap.error("--run: each NAME once")
    if args.baseline is not None and args.baseline not in runs:
        ap.error(f"--baseline {args.baseline}: not a --run NAME ({', '.join(runs)})")
    missing = [run_file(pattern, d) for pattern in runs.values() for d in args.sets
               if not Path(run_file(pattern, d)).is_file()]
    if missing:
        ap.error(f"no evaluate JSON at {', '.join(missing)}")
    metrics = args.metric or list(METRICS)
    if args.separation is not None and not args.separation > 0:
        ap.error(f"--separation {args.separation}: give a positive number of degrees")
    print(f"{len(args.sets)} sets; 95 % intervals over the scenes ({args.draws} draws)")
    print("| run | figure | pooled mean [95 %] | mean of sets | scenes counted |"
          + (f" minus {args.baseline} [95 %] |" if args.baseline else ""))
    print("|---|---|---|---|---|" + ("---|" if args.baseline else ""))
    for name, pattern in runs.items():
        for metric in metrics:
            v, w, names = scene_figures(args.sets, pattern, metric)
            est, low, high = recording_bootstrap(v, w, draws=args.draws)
            row = (f"| {name} | {metric} | {est:.3f} [{low:.3f}, {high:.3f}] | "
                   f"{set_mean(args.sets, pattern, metric):.3f} | {int(torch.isfinite(v).sum())} |")
            if args.baseline:
                if name == args.baseline:
                    row += " |"
                else:
                    b, _, bnames = scene_figures(args.sets, runs[args.baseline], metric)
                    if bnames != names:
                        raise SystemExit(f"{name} and {args.baseline} hold different scenes")
                    d, dlow, dhigh = recording_bootstrap(v, w, baseline=b, draws=args.draws)
                    row += f" {d:+.3f} [{dlow:+.3f}, {dhigh:+.3f}] |"
            print(row)
    if args.separation is not None:
        print()
        print(f"| run | figure | turn separation < {args.separation:g} deg: mean [95 %] (scenes) | "
              f">= {args.separation:g} deg: mean [95 %] (scenes) |")
        print("|---|---|---|---|")
        for name, pattern in runs.items():
            sep, _, _ = scene_figures(args.sets, pattern, "turn_separation_deg")
            for metric in FRONT_BACK:
                v, w, _ = scene_figures(args.sets, pattern, metric)
                cells = []
                for part in (sep < args.separation, sep >= args.separation):
                    n = int((part & torch.isfinite(v)).sum())
                    if n == 0:
                        cells.append("none")
                        continue
                    est, low, high = recording_bootstrap(v[part], w[part], draws=args.draws)
                    cells.append(f"{est:.3f} [{low:.3f}, {high:.3f}] ({n})")
                print(f"| {name} | {metric} | {cells[0]} | {cells[1]} |")
    print()
    for name, pattern in runs.items():
        v, _, names = scene_figures(args.sets, pattern, "front_back_resolved")
        bad = [f"{n} {float(x):.2f}" for n, x in zip(names, v, strict=True) if float(x) > args.above]
        print(f"{name}: {len(bad)} of {int(torch.isfinite(v).sum())} scenes above {args.above} "
              f"front-back: {', '.join(bad)}")


if __name__ == "__main__":
    main()
