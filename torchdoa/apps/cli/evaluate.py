"""``torchdoa evaluate``: the metrics and objectives of a dataset split."""
import json
import sys
from pathlib import Path

from .parser import load_dataset_arg, resolve_params

NAME = "evaluate"
HELP = "metrics and objectives of a dataset"
EXAMPLE = "torchdoa evaluate ../shared/data/kemar-dev --config configs/paper_best.toml --json"
PARENTS = ("params", "dataset", "json", "progress")


def add_arguments(p) -> None:
    p.add_argument("--lambda", dest="lam", type=float, default=0.5)
    p.add_argument("--calibrate", action="store_true",
                   help="calibrate the ear distance on split train first")
    p.add_argument("--plot-dir", type=Path, help="write a track plot per recording")
    p.add_argument("--track", action="store_true",
                   help="also run the talker tracker (yaw from REC.yaw.csv) and score its track: "
                        "RMSE over speech, coverage, false tracks, onset to track, front-back")
    p.add_argument("--baseline", type=Path, metavar="CONFIG",
                   help="also evaluate this configuration (its ear distance, else the one "
                        "above) and give each recording's MAE minus the baseline's, with a 95 %% "
                        "interval from a paired bootstrap over the recording's talker turns "
                        "(e.g. configs/robot_noise.toml against plain PHAT on recordings no "
                        "choice has seen); with --plot-dir, drawn in DIR/baseline.png")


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
    # the baseline's file is read before any work, so a bad one fails at once
    base = None if args.baseline is None else baseline_params(args.baseline, params)
    progress = not args.no_progress
    ev = Pipeline(params, ds.sample_rate).evaluate(recs, args.lam, progress=progress)
    baseline = None if base is None else _baseline(args.baseline, base, recs, ds, args.lam, ev, progress)
    tracked = None
    if args.track or params.track:
        from tqdm.auto import tqdm

        from ...core.tracking import recording_track, score_recording_track, weighted_track_metrics

        columns = [recording_track(tr, rec, params)
                   for rec, tr in tqdm(list(zip(recs, ev.tracks, strict=True)), desc="track",
                                       unit="recording", disable=not progress)]
        per = [score_recording_track(c, tr.times, rec, good=tr.good, azimuth=tr.azimuth)
               for c, tr, rec in zip(columns, ev.tracks, recs, strict=True)]
        tracked = (columns, per, weighted_track_metrics(per, [r.weight for r in recs]))
    if args.json:
        from ...io.reports import jsonable

        report = ev.to_json()
        if tracked is not None:
            for entry, m in zip(report["recordings"], tracked[1], strict=True):
                entry["track"] = m
            report["track"] = tracked[2]
        if baseline is not None:
            report["baseline"] = baseline
        print(json.dumps(jsonable(report)))
    else:
        print(f"dataset {ds.name}, split {args.split}, parameters: {params.to_dict()}")
        print(ev.table())
        if tracked is not None:
            print(track_table(recs, tracked[1], tracked[2]))
        if baseline is not None:
            print(baseline_table(recs, ev, baseline))
    if args.plot_dir and baseline is not None:
        from ...io.plots import plot_mae_differences

        name = Path(args.config).stem if args.config else "these parameters"
        path = plot_mae_differences({name: baseline["mae_difference_by_recording"]},
                                    Path(args.baseline).stem, Path(args.plot_dir) / "baseline.png",
                                    scored=f"{ds.name}, split {args.split}")
        print(f"wrote {path}", file=sys.stderr)
    if args.plot_dir:
        from ...io.plots import plot_track

        for i, (rec, track) in enumerate(zip(recs, ev.tracks, strict=True)):
            yaw = getattr(rec, "yaw", None)
            path = plot_track(track, Path(args.plot_dir) / f"{rec.id}.png", rec.labels,
                              title=f"{ds.name} {rec.id}",
                              talker=None if tracked is None else tracked[0][i],
                              yaw_deg=None if yaw is None else yaw.at(track.times))
            print(f"wrote {path}", file=sys.stderr)
    return 0


def baseline_params(path, params):
    """The ``--baseline`` file's parameters (its errors naming the file), with the ear
    distance of the configuration it is compared with where the file has none: the
    command's flags are for that configuration, not the baseline."""
    from ...io.config import params_from_table, params_table

    table = dict(params_table(path))
    table.setdefault("ear_distance_m", params.ear_distance_m)
    return params_from_table(table, path)


def _baseline(path, base, recs, ds, lam, ev, progress: bool = False) -> dict:
    """The baseline configuration's evaluation and each recording's MAE difference,
    ``[ours - baseline, low, high]`` (deg, a paired turn bootstrap)."""
    from ...core.pipeline import Pipeline, recording_turn_errors
    from ...functional.metrics import paired_turn_bootstrap

    bev = Pipeline(base, ds.sample_rate).evaluate(recs, lam, progress=progress)
    diff = {rec.id: list(paired_turn_bootstrap(*recording_turn_errors(ours, rec),
                                               *recording_turn_errors(theirs, rec)))
            for rec, ours, theirs in zip(recs, ev.tracks, bev.tracks, strict=True)}
    report = bev.to_json()
    return {"config": str(path), "params": base.to_dict(), "objectives": report["objectives"],
            "recordings": report["recordings"], "mae_difference_by_recording": diff}


def baseline_table(recs, ev, baseline) -> str:
    """Each recording's MAE, the baseline's and the difference with its interval (``*``:
    the interval excludes 0), as text."""
    theirs = {r["id"]: r for r in baseline["recordings"]}
    lines = ["", f"against the baseline {baseline['config']} (MAE in deg; difference: ours minus "
                 f"the baseline's, 95 % interval over talker turns, * where it excludes 0)",
             f"{'id':8} {'mae':>7} {'baseline':>8} {'difference':>26}"]
    for rec, r in zip(recs, ev.recordings, strict=True):
        d, lo, hi = baseline["mae_difference_by_recording"][rec.id]
        mark = "*" if lo > 0 or hi < 0 else " "
        lines.append(f"{rec.id:8} {r.mae_deg:7.2f} {theirs[rec.id]['mae_deg']:8.2f} "
                     f"{d:+9.2f} [{lo:+6.2f}, {hi:+6.2f}]{mark}")
    return "\n".join(lines)


def track_table(recs, per, weighted) -> str:
    """The track metrics per recording and their sigma-weighted means, as text."""
    head = (f"{'id':8} {'weight':>6} {'rmse_deg':>9} {'coverage':>9} {'false':>7} {'onset_s':>8} "
            f"{'front_back':>10} {'after_turn':>10} {'resolved':>9} {'unasked':>8} {'turn_sep':>8} "
            f"{'lost_onset':>10} {'lost_meas':>9} {'false_meas':>10}")
    lines = ["", "talker track (after_turn: front-back after the first 30 deg head turn, "
             "while the talker stays put, nan without one; resolved: the same until the talker "
             "crosses the interaural axis with the head still, after which no measurement tells "
             "the path from its mirror; unasked: the resolved share confused while the tracker asked "
             "for no head turn; turn_sep: deg between the readings of the talker and its mirror "
             "hypothesis after the first turn; lost_onset: speech time before each "
             "turn's first track on target; lost_meas: before its first selected frame on target, "
             "which a tracker covers only by holding the place of an earlier turn; false_meas: "
             "non-speech time with a selected frame away from where the talker last was, the "
             "false directions the selection feeds the tracker)", head]

    def row(name, w, m):
        return (f"{name:8} {w:>6} {m['rmse_deg']:9.2f} {m['coverage']:9.3f} {m['false_track_frac']:7.3f} "
                f"{m['onset_to_track_s']:8.2f} {m['front_back_confusion']:10.3f} "
                f"{m['front_back_after_turn']:10.3f} {m['front_back_resolved']:9.3f} "
                f"{m['front_back_unasked']:8.3f} {m['turn_separation_deg']:8.1f} "
                f"{m['uncovered_onset']:10.3f} "
                f"{m['uncovered_before_measurement']:9.3f} {m['false_measured_frac']:10.3f}")

    for rec, m in zip(recs, per, strict=True):
        lines.append(row(rec.id, f"{rec.weight:g}", m))
    lines.append(row("weighted", "", weighted))
    return "\n".join(lines)
