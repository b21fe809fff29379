"""``torchdoa compare``: frame selectors side by side, leave-one-recording-out."""
import json
import sys
from pathlib import Path

from ...io.config import load_params
from .parser import (
    OBJECTIVE_NAMES,
    ear_distance_from_dataset,
    ear_distance_note,
    extra_recordings,
    load_dataset_arg,
    number_list,
    resolve_params,
    say,
)

NAME = "compare"
HELP = "frame selectors side by side, leave-one-recording-out"
EXAMPLE = "torchdoa compare ../shared/data/kemar-dev --frames 0.2,0.34 --plot compare.png"
PARENTS = ("params", "dataset", "json", "progress")


def add_arguments(p) -> None:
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
    p.add_argument("--plot", type=Path, help="PNG of F1, MSE and latency per frame size; with "
                   "--weightings, of each recording's MAE minus --mae-baseline's with its interval")
    p.add_argument("--weightings",
                   help="compare these timing methods instead (comma-separated, e.g. "
                        "phat,scot,cc,xcorr) with the --voice selector, thresholds (and "
                        "learned_phat's network) fitted per fold; prints each recording of "
                        "--focus on its own and the TorchScript compute per chunk")
    p.add_argument("--mae-baseline", default="phat", metavar="WEIGHTING",
                   help="--weightings: where this timing is among them, print each other's "
                        "per-recording MAE minus its, with a 95%% interval (paired bootstrap "
                        "over the recording's talker turns): worse, or within what the turns "
                        "tell (default phat)")
    p.add_argument("--weighting-steps", type=int, default=400,
                   help="--weightings learned_phat: training steps of each fold's network")
    p.add_argument("--weighting-extra", action="append", type=Path, metavar="DATASET",
                   help="--weightings learned_phat: a dataset (e.g. torchdoa simulate scenes "
                        "of configs/simulate/weighting_training.toml) every fold's network is "
                        "also trained on; never scored, never held out (repeatable)")
    p.add_argument("--floor-in-training", action="store_true",
                   help="--weightings learned_phat with --band-floor F: train each fold's network "
                        "with the floor in place (default: a network trained without it, the "
                        "floor added at inference)")
    p.add_argument("--phat-regret", type=float, default=0.0, metavar="MU",
                   help="--weightings learned_phat: each fold's network is trained on its loss "
                        "plus MU times each frame's excess over plain PHAT's loss (default 0)")
    p.add_argument("--choose", metavar="OPTION=V1,V2,...",
                   help="--weightings learned_phat (or another timing with a network): each fold "
                        "chooses OPTION (band_floor, band_floor_snr, agree_lags, "
                        "disagree_confidence: read at inference only) among the values by a "
                        "leave-one-recording-out inside its training recordings (a network per "
                        "pair of held-out recordings: n(n-1)/2 more trainings); --write-config "
                        "takes the value the outer folds score best, e.g. "
                        "--choose band_floor_snr=0,2,3")
    p.add_argument("--fit-min-confidence", action="store_true",
                   help="a confidence-gated --voice (srmr+confidence, srmr+confidence+silero): "
                        "fit its --min-confidence per fold with the thresholds (1, i.e. off, "
                        "or a 5-50%% quantile of the training speech frames' confidences)")
    p.add_argument("--min-recall", type=float, default=0.0,
                   help="the per-fold fits' floor on the training recordings' sigma-weighted "
                        "recall (default 0: none; the grid's robust rule uses 0.7)")
    p.add_argument("--write-config", type=Path,
                   help="--weightings with one timing and one frame size: write that "
                        "configuration with its thresholds (and fitted gate) fitted on every "
                        "recording by the folds' rule, the held-out figures in its header; "
                        "with --track-candidates, the tracker that rule picks among the "
                        "candidates on every recording (and --track-extra) at once")
    p.add_argument("--track", action="store_true",
                   help="--weightings: also run the talker tracker (the --track-* options) "
                        "over each held-out recording with its fold's model and decisions, and "
                        "score it as evaluate --track does (on too where the --config says track)")
    p.add_argument("--track-candidates", type=int, default=0, metavar="N",
                   help="--track (implied): search the tracker's options in each fold, N candidates "
                        "(the given options first, then a Sobol draw of the tracker space), "
                        "chosen on the fold's training recordings (default 0: as given)")
    p.add_argument("--track-seed", type=int, default=0, help="--track-candidates: the draw's seed")
    p.add_argument("--false-weight", type=float, default=1.0,
                   help="--track-candidates: the folds minimise 1 - coverage + W * the false-track "
                        "share (default 1, as optimize --method track)")
    p.add_argument("--track-extra", action="append", type=Path, metavar="DATASET",
                   help="--track-candidates: a dataset (e.g. torchdoa simulate scenes of "
                        "configs/simulate/front_back.toml, with head turns) in every fold's "
                        "tracker search, its frames under the fold's model and rule; never "
                        "scored, never held out (repeatable)")
    p.add_argument("--front-back-weight", type=float, default=0.0,
                   help="--track-candidates: + this times the front-back confusion share after "
                        "the first head turn, until the talker crosses the interaural axis with "
                        "the head still (front_back_resolved), in the folds' cost (recordings "
                        "with REC.yaw.csv, e.g. --track-extra scenes; default 0, off, as optimize "
                        "--method track)")
    p.add_argument("--track-space", metavar="FILE",
                   help="--track-candidates: a [track] TOML table of the tracker's options to "
                        "search (ranges and birth_count, as configs/track_space.toml without "
                        "the framing, thresholds and selector; default: every option over "
                        "configs/track_space.toml's ranges, with weight_power 1-30 on a log "
                        "scale)")
    p.add_argument("--focus", help="recordings whose held-out MAE --weightings prints on "
                                   "their own (default: those of the highest weight)")


def run(args) -> int:
    from ...experiments.compare import COMPARE_HEADER, compare_selectors, rows_to_json

    ds = load_dataset_arg(args)
    base = resolve_params(args, ds)
    if args.track_candidates < 0:
        raise ValueError(f"--track-candidates must be >= 0, got {args.track_candidates}")
    if args.weightings:
        return _weightings(args, ds, base)
    if args.track or args.track_candidates or args.track_space:
        raise ValueError("--track scores the tracker of --weightings rows: give --weightings")
    reference = None
    if args.reference:
        reference = load_params(args.reference, base.ear_distance_m)
    rows = compare_selectors(ds.split(args.split), base,
                             [s.strip() for s in args.selectors.split(",")],
                             number_list(args.frames, "--frames"), args.objective, args.lam,
                             args.tolerance, selector_epochs=args.epochs,
                             selector_tolerance_deg=args.selector_tolerance,
                             fit_probability_thresholds=args.fit_probability_thresholds,
                             reference=reference if reference is not None else True,
                             progress=say(args), fit_min_confidence=args.fit_min_confidence,
                             min_recall=args.min_recall)
    if args.json:
        print(json.dumps({"rows": rows_to_json(rows)}))
    else:
        print(COMPARE_HEADER)
        for r in rows:
            print(r.markdown())
    if args.plot:
        from ...io.plots import plot_compare

        print(f"wrote {plot_compare(rows, args.plot)}", file=sys.stderr)
    return 0


def _weightings(args, ds, base) -> int:
    from ...experiments.compare import compare_weightings, weightings_header
    from ...io.reports import jsonable
    from .evaluate import track_table

    recs = ds.split(args.split)
    names = [w.strip() for w in args.weightings.split(",")]
    frames = number_list(args.frames, "--frames")
    if args.write_config and (len(names) != 1 or len(frames) != 1):
        raise ValueError("--write-config writes one configuration: give one --weightings "
                         "timing and one --frames size")
    if args.plot and args.mae_baseline not in names:
        raise ValueError(f"--plot with --weightings draws each recording's MAE minus "
                         f"{args.mae_baseline}'s: give {args.mae_baseline} among the weightings "
                         "(or another --mae-baseline)")
    space = {}
    if (args.track_extra or args.front_back_weight) and args.track_candidates < 2:
        raise ValueError("--track-extra and --front-back-weight shape the per-fold tracker "
                         "search: give --track-candidates N (N >= 2)")
    if not args.front_back_weight >= 0:
        raise ValueError(f"--front-back-weight must be >= 0, got {args.front_back_weight}")
    if args.track_space:
        if args.track_candidates < 2:
            raise ValueError("--track-space is the space of the per-fold tracker search: give "
                             "--track-candidates N (N >= 2)")
        from ...tuning.track import load_track_space

        space = {"track_space": load_track_space(args.track_space)}
    track_extra = extra_recordings(args.track_extra, ds, "--track-extra")
    top = max(r.weight for r in recs)
    focus = ([f.strip() for f in args.focus.split(",")] if args.focus
             else [r.id for r in recs if r.weight == top])
    rows = compare_weightings(recs, base, names, frames, args.objective, args.lam,
                              args.tolerance, weighting_steps=args.weighting_steps,
                              weighting_extra=extra_recordings(args.weighting_extra, ds,
                                                               "--weighting-extra"),
                              progress=say(args), fit_min_confidence=args.fit_min_confidence,
                              floor_in_training=args.floor_in_training,
                              min_recall=args.min_recall,
                              track=args.track or base.track or args.track_candidates > 0,
                              track_candidates=args.track_candidates, track_seed=args.track_seed,
                              false_weight=args.false_weight,
                              track_extra=track_extra,
                              front_back_weight=args.front_back_weight,
                              mae_baseline=args.mae_baseline, phat_regret=args.phat_regret,
                              choices=_choices(args.choose),
                              **space)
    if args.json:
        print(json.dumps({"selector": base.voice, "rows": [jsonable(vars(r)) for r in rows]}))
    else:
        print(f"selector {base.voice}, leave-one-recording-out (thresholds fitted per fold for "
              f"{args.objective})")
        print(weightings_header(focus))
        print("\n".join(r.markdown(focus) for r in rows))
        differences = [r for r in rows if r.mae_difference_by_recording]
        if differences:
            print(f"\nMAE minus {args.mae_baseline}'s, deg, [95 % interval, talker turns resampled "
                  "in pairs]; * where the interval excludes 0")
            print("| weighting | frame (s) | " + " | ".join(x.id for x in recs) + " |\n"
                  + "|---" * (2 + len(recs)) + "|")
            for r in differences:
                print(f"| {r.weighting} | {r.frame_s:.2f} | " + " | ".join(
                    _difference_cell(*r.mae_difference_by_recording[x.id]) for x in recs) + " |")
        for r in rows:
            if r.chosen_by_recording:
                each = ", ".join(f"{k} {v:g} (" + " / ".join(
                    f"{b}: {o:.5g}" for b, o in r.choice_scores_by_recording[k].items()) + ")"
                    for k, v in r.chosen_by_recording.items())
                outer = " / ".join(f"{b}: {o:.5g}" for b, o in r.choice_scores.items())
                print(f"{r.weighting} at {r.frame_s:.2f} s: {r.chosen_option} chosen per fold "
                      f"(inner held-out {args.objective} of each value): {each}; every fold at "
                      f"each value: {outer}, deployed {r.choice_deployed:g}")
            if r.min_confidence_by_recording:
                gates = ", ".join(f"{k} {v:.3g}" for k, v in r.min_confidence_by_recording.items())
                print(f"{r.weighting} at {r.frame_s:.2f} s: min_confidence fitted per fold: {gates}")
            if r.track:
                print(f"\n{r.weighting} at {r.frame_s:.2f} s, held out:"
                      + track_table(recs, [r.track_by_recording[x.id] for x in recs], r.track))
            for rec_id, options in r.track_options_by_recording.items():
                chosen = ", ".join(f"{k[6:]} {v:.3g}" for k, v in options.items())
                print(f"  tracker chosen without {rec_id}: {chosen}")
    if args.plot:
        from ...io.plots import plot_mae_differences

        series = {f"{r.weighting} ({r.frame_s:.2f} s)": r.mae_difference_by_recording
                  for r in rows if r.mae_difference_by_recording}
        print(f"wrote {plot_mae_differences(series, args.mae_baseline, args.plot)}", file=sys.stderr)
    if args.write_config:
        _write_config(args, recs, base.replace(timing=names[0], frame_s=frames[0]), rows[0],
                      space, track_extra, ear_distance_from_dataset(args, ds))
    return 0


def _choices(text):
    """``--choose OPTION=V1,V2,...`` as ``(option, values)``, or ``None``."""
    if not text:
        return None
    option, sep, values = text.partition("=")
    if not sep or not option.strip():
        raise ValueError(f"--choose takes OPTION=V1,V2,..., e.g. band_floor_snr=0,2,3, got {text!r}")
    return option.strip(), number_list(values, "--choose")


def _difference_cell(diff: float, low: float, high: float) -> str:
    if diff != diff:
        return "no frame kept"
    if low != low:
        return f"{diff:+.2f}"
    sure = "*" if low > 0 or high < 0 else ""
    return f"{diff:+.2f} [{low:+.2f}, {high:+.2f}]{sure}"


def _option_flags(p) -> str:
    """The flags of ``p``'s options that differ from the defaults, for the written
    config's command line; the fitted ones (thresholds, gate, ear distance) and those
    the line already gives are left out."""
    from ...io.config import Params
    from .parser import PARAM_FLAGS

    skip = {"voice", "timing", "frame_s", "confidence_timing", "low", "high", "min_confidence",
            "ear_distance_m"}
    default = Params()
    out = []
    for flag, (field, _, _) in PARAM_FLAGS.items():
        value = getattr(p, field)
        if field in skip or value == getattr(default, field):
            continue
        out.append(f" {flag} {value:g}" if isinstance(value, float) else f" {flag} {value}")
    return "".join(out)


def _write_config(args, recs, p, row, space=None, track_extra=(), dataset_ear_distance=False) -> None:
    import math

    from ...core.tracking import weighted_track_metrics
    from ...experiments.compare import deployed_params, deployed_tracker, option_value
    from ...io.config import save_params
    from ...weightings import get_weighting

    chose = bool(row.chosen_by_recording)
    option = row.chosen_option
    deployed = deployed_params(recs, p.replace(**{option: option_value(option, row.choice_deployed)})
                               if chose else p,
                               args.objective, args.lam, args.fit_min_confidence, args.min_recall)
    searched = []
    if args.track_candidates > 1:
        # The folds searched the tracker on their training recordings; the deployed one is
        # searched by the same rule on all of them, under the deployed model and thresholds.
        deployed, found = deployed_tracker(recs, deployed, args.track_candidates, args.track_seed,
                                           false_weight=args.false_weight,
                                           front_back_weight=args.front_back_weight,
                                           extra=track_extra, **(space or {}))
        mine = weighted_track_metrics(found.in_sample()[:len(recs)], [r.weight for r in recs])
        held = row.track or {}
        searched = [
            f"The tracker's options below: the lowest track cost of {args.track_candidates} candidates"
            + (f" of {args.track_space}" if args.track_space else "")
            + f" (seed {args.track_seed}) on all {len(recs)} recordings"
            + (f" and {len(track_extra)} --track-extra ones" if track_extra else "")
            + f", in-sample coverage {mine['coverage']:.3f}, false-track share "
            f"{mine['false_track_frac']:.3f}; held out, under each fold's own choice: coverage "
            f"{held.get('coverage', math.nan):.3f}, false-track share "
            f"{held.get('false_track_frac', math.nan):.3f}."]
    trained = get_weighting(p.timing).needs_model
    each = ", ".join(f"{k} {v:.2f}" for k, v in row.mae_by_recording.items())
    flags = (f"--weightings {p.timing} --frames {p.frame_s:g} --voice {p.voice} "
             f"--confidence-timing {p.confidence_timing} --objective {args.objective}"
             + _option_flags(p)
             + (" --fit-min-confidence" if args.fit_min_confidence else "")
             + (f" --min-recall {args.min_recall:g}" if args.min_recall else "")
             + "".join(f" --weighting-extra {e}" for e in args.weighting_extra or [])
             + (f" --choose {args.choose}" if chose else "")
             + (f" --track-candidates {args.track_candidates} --track-seed {args.track_seed}"
                + (f" --track-space {args.track_space}" if args.track_space else "")
                + "".join(f" --track-extra {e}" for e in args.track_extra or [])
                + (f" --false-weight {args.false_weight:g}" if args.false_weight != 1 else "")
                + (f" --front-back-weight {args.front_back_weight:g}" if args.front_back_weight else "")
                if searched else ""))
    fitted = "thresholds" + (", gate" if args.fit_min_confidence else "") + (
        " and network" if trained else "")
    save_params(deployed, args.write_config, "\n".join([
        f"torchdoa compare {args.dataset or ''} {flags}",
        f"Held out (leave-one-recording-out over {len(recs)} recordings, {fitted} fitted per fold):",
        f"  F1 {row.f1:.3f}, MSE {row.mse:.4f} rad^2 (RMSE {math.degrees(math.sqrt(row.mse)):.1f} "
        f"deg), MAE {row.mae_deg:.2f} deg; per recording: {each}.",
        *([f"{option} {row.choice_deployed:g}: the value the folds scored best "
           f"({', '.join(f'{b}: {o:.4g}' for b, o in row.choice_scores.items())}); each "
           f"fold's own, chosen inside it: "
           + ", ".join(f"{k} {v:g}" for k, v in row.chosen_by_recording.items()) + "."]
          if chose else []),
        "The thresholds" + (" and min_confidence" if args.fit_min_confidence else "")
        + " below are fitted on all of them by the same rule"
        + (" (the timing's own model file)." if trained else "."),
        *searched,
        *([ear_distance_note(p.ear_distance_m)] if dataset_ear_distance else []),
    ]), omit=("ear_distance_m",) if dataset_ear_distance else ())
    print(f"wrote {args.write_config}", file=sys.stderr)
