"""``torchdoa optimize``: the grid or TPE search over Table 2, or gradient tuning."""
import json
import math
import sys
import time
from pathlib import Path

from ...io.config import save_params
from ...io.reports import jsonable
from ...selectors import get_selector
from ...tuning.validation import ROBUST_MIN_RECALL, ROBUST_RANK, ROBUST_SMOOTH_PAIRS
from ...weightings import get_weighting
from .parser import (
    OBJECTIVE_NAMES,
    ear_distance_from_dataset,
    ear_distance_note,
    extra_recordings,
    load_dataset_arg,
    resolve_params,
)

NAME = "optimize"
HELP = "grid or TPE search over Table 2, or gradient tuning"
EXAMPLE = "torchdoa optimize ../shared/data/kemar-dev --method tpe --write-config tuned.toml"
PARENTS = ("params", "dataset", "json", "progress")
KEYS = ("voice", "timing", "frame_s", "step", "low", "high")


def add_arguments(p) -> None:
    p.add_argument("--method", choices=["grid", "tpe", "gradient", "track"], default="tpe",
                   help="grid, tpe: Table 2 (frame selection and timing); gradient: the soft "
                        "pipeline (band exponents of phat_beta, or with a noise-aware --timing "
                        "its noise time constant and SNR or whitening options; D and the "
                        "thresholds); track: the talker tracker's options with the framing and "
                        "thresholds that feed it (configs/track_space.toml), scored by track "
                        "coverage and false-track time, cross-validated (--validate, default "
                        "auto)")
    p.add_argument("--objective", choices=list(OBJECTIVE_NAMES), default="joint_reg")
    p.add_argument("--lambda", dest="lam", type=float, default=0.5)
    p.add_argument("--space", type=Path, help="search space TOML (default configs/table2.toml's; "
                                              "--method track: a [track] table, default "
                                              "configs/track_space.toml's)")
    p.add_argument("--candidates", type=int, default=256,
                   help="track: parameter sets drawn (a Sobol sequence; the --config's first)")
    p.add_argument("--false-weight", type=float, default=1.0,
                   help="track: the cost is (1 - coverage) + this times the false-track share")
    p.add_argument("--front-back-weight", type=float, default=0.0,
                   help="track: + this times the front-back confusion share after the first "
                        "head turn, until the talker crosses the interaural axis with the head "
                        "still (front_back_resolved; recordings with REC.yaw.csv; default 0, off)")
    p.add_argument("--train-extra", action="append", type=Path, metavar="DATASET",
                   help="grid and track: recordings in every fold's training (and the "
                        "ranking's, and every nested inner fold's), never held out nor "
                        "scored (e.g. torchdoa simulate scenes: with robot noise, configs/"
                        "simulate/table1_front.toml; with head turns, front_back.toml); "
                        "repeatable")
    p.add_argument("--trials", type=int, default=1000,
                   help="tpe: the trials this run adds (a resumed study keeps its earlier "
                        "ones and gains N more)")
    p.add_argument("--until", type=int,
                   help="tpe, instead of --trials: run until the study holds this many "
                        "completed trials, every worker's and every earlier run's counted")
    p.add_argument("--heartbeat", type=int, default=10,
                   help="tpe on a database (sqlite://, postgresql+psycopg://): seconds between "
                        "the running trials' heartbeats; a killed worker's trials are marked "
                        "failed after three missed beats")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--storage", help="optuna storage URL or journal file (default STUDY.journal)")
    p.add_argument("--study", help="study name (default: one derived from the recordings, "
                                    "objective, space and parameters, so the same search "
                                    "resumes and another one never shares its trials)")
    p.add_argument("--batch", type=int, default=4, help="TPE trials asked together")
    p.add_argument("--continuous", action="store_true",
                   help="TPE: frame and step continuous (default: on the grid's 0.05 values, "
                        "which lets trials share features)")
    p.add_argument("--steps", type=int, default=300, help="gradient: optimizer steps")
    p.add_argument("--lr", type=float, default=0.05, help="gradient: Adam learning rate")
    p.add_argument("--bands", type=int, default=16,
                   help="gradient: phat_beta's bands (not used by a noise-aware timing)")
    p.add_argument("--eval-every", type=int, default=25,
                   help="gradient: steps between hard evaluations")
    p.add_argument("--no-early-stopping", action="store_true",
                   help="gradient with --validate: descend on all of each fold's training "
                        "recordings and take the best checkpoint on them (the in-sample "
                        "protocol, scored held out)")
    p.add_argument("--patience", type=int, default=4,
                   help="gradient with --validate: stop after this many hard evaluations "
                        "without a better early-stopping value")
    p.add_argument("--fixed-ear-distance", action="store_true",
                   help="gradient: hold D fixed as the other methods do")
    p.add_argument("--write-config", type=Path, help="store the best parameters as TOML")
    p.add_argument("--plots", type=Path, help="folder for PNG figures like the paper's Fig. 7-13")
    p.add_argument("--validate", default=None,
                   help="grid and tpe: rank configurations (trials) by their cross-validated "
                        "objective, the thresholds fitted on the training folds; gradient: one "
                        "descent per fold on its training recordings, early stopping on every "
                        "third of them, each held-out recording scored with its fold's result; "
                        "track: each fold's choice of the tracker on its training recordings: "
                        "loo, kfold:K, sets (track with --train-extra: each fold holds out the "
                        "dataset or one --train-extra set and chooses on the others), "
                        "split (train on split train, score split test; with --split all), "
                        "auto (loo up to 20 recordings, else kfold:5; the grid's default) or "
                        "none (the paper's in-sample protocol; the default of tpe and "
                        "gradient)")
    p.add_argument("--min-f1", type=float, default=0.0,
                   help="grid and cross-validated tpe: no threshold pair whose "
                        "sigma-weighted F1 (on the recordings it is fitted on) is below this "
                        "can be chosen (default 0: the paper's objective as it is)")
    p.add_argument("--min-recall", type=float, default=None,
                   help="grid and cross-validated tpe: no threshold pair whose sigma-weighted "
                        "recall of the speech frames (on the recordings it is fitted on) is "
                        f"below this can be chosen (their default {ROBUST_MIN_RECALL:g}; 0: no floor)")
    p.add_argument("--fallback-recall", type=float, default=None, metavar="F",
                   help="grid: where no configuration meets --min-recall on the recordings a "
                        "choice is fitted on (all of them, or a nested outer fold's training "
                        "recordings), choose under this lower floor instead (e.g. --min-recall "
                        "0.8 --fallback-recall 0.7; default: none, such a fold fails)")
    p.add_argument("--smooth-pairs", type=int, default=None, metavar="R",
                   help="grid and cross-validated tpe: choose a threshold pair by the mean "
                        "objective of the pairs within R grid steps of it in low and high (a "
                        f"pair next to a worse one loses; their default {ROBUST_SMOOTH_PAIRS}; "
                        "0: its own value)")
    p.add_argument("--smooth-framing", type=int, default=0, metavar="R",
                   help="grid with --validate: rank the configurations by the mean held-out "
                        "(and nested) objective over the frame sizes and steps within R grid "
                        "steps of each (a choice next to worse ones loses, so the folds' "
                        "choices scatter less; default 0: each its own)")
    p.add_argument("--rank", choices=("one-se", "best"), default=None,
                   help="grid and tpe with --validate: how the cross-validated rankings (held "
                        "out and each nested outer fold's; tpe: among its trials) choose a "
                        "configuration. one-se (the "
                        "default): the one-standard-error rule, among the configurations "
                        "whose held-out objective is within one standard error (over the "
                        "held-out recordings) of the best, the one with the highest held-out "
                        "F1; best: the best held-out value. Under --validate none the "
                        "in-sample best, as the paper")
    p.add_argument("--threshold-quantiles", type=int, default=0, metavar="K",
                   help="grid: only threshold pairs whose low and high are the grid values "
                        "at K-quantiles of the fitting recordings' speech-frame ratios (K = "
                        "10: deciles, as compare fits them; default 0: every pair); with "
                        "the recall floor, without smoothing (a quantile pair's grid "
                        "neighbours are not quantile pairs)")
    p.add_argument("--paper-thresholds", action="store_true",
                   help="grid: choose the thresholds by the objective as it is (Eq. 15: "
                        "no recall floor, no smoothing; the same as --min-recall 0 "
                        "--smooth-pairs 0). The default rule was chosen by nested "
                        "cross-validation (benchmarks/README.md)")
    p.add_argument("--nested", action="store_true",
                   help="grid and tpe: also nested cross-validation, an honest estimate of "
                        "the whole procedure: each outer fold's configuration is chosen by a "
                        "leave-one-out search on the other recordings alone (tpe: one "
                        "search of --trials per outer fold)")


def _grid(args, recs, space, base):
    """The grid's best per objective: ``(best, n_evaluated, [(objective, params)])``;
    with folds, ranked by the held-out objective (``args.validation`` gets the report)."""
    from ...tuning.grid import grid_search
    from ...tuning.validation import parse_validate

    folds = parse_validate(args.validate or "auto", len(recs), [r.split for r in recs])
    extra = args.extra
    res = grid_search(recs + extra, space, base, args.lam, progress=not args.no_progress,
                      folds=folds or None, nested=args.nested, min_f1=args.min_f1,
                      min_recall=args.min_recall, smooth_pairs=args.smooth_pairs,
                      threshold_quantiles=args.threshold_quantiles,
                      smooth_framing=args.smooth_framing if folds else 0,
                      fallback_recall=args.fallback_recall, extra=len(extra),
                      one_se=args.rank == "one-se" and bool(folds))
    held = bool(folds)
    # The objective asked for must have a best (argbest's error says why not); another
    # objective with no admissible configuration is left out of the table.
    bests = [(name, res.argbest(name, held)) for name in OBJECTIVE_NAMES
             if name == args.objective or res.has_best(name, held)]
    if held:
        args.validation = _validation_report(args, res, recs, folds)
        if extra:
            args.validation["train_extra"] = [r.id for r in extra]
    if args.plots:
        from ...io.plots import plot_grid

        for path in plot_grid(res, args.plots, args.objective):
            print(f"wrote {path}", file=sys.stderr)
    return dict(bests)[args.objective], res.n_evaluated, bests


def _score_folds(recs, folds, params_of, lam: float):
    """Each fold's held-out recordings scored by the pipeline with ``params_of(fold)``:
    the results and the parameters, each in recording order."""
    from ...core.pipeline import Pipeline

    results, params = {}, {}
    for f, members in enumerate(folds):
        p = params_of(f)
        ev = Pipeline(p, recs[0].sample_rate).evaluate([recs[i] for i in members], lam)
        for i, r in zip(members, ev.recordings, strict=True):
            results[i], params[i] = r, p
    order = sorted(results)
    return [results[i] for i in order], [params[i] for i in order]


def _part(results, objectives) -> dict:
    """Objectives and per-recording scores of one column of the validation report."""
    return {"objectives": objectives,
            "recordings": {r.id: {"f1": r.f1, "mse": r.mse,
                                  "rmse_deg": math.degrees(math.sqrt(r.mse)),
                                  "mae_deg": r.mae_deg} for r in results}}


def _validation_report(args, res, recs, folds) -> dict:
    """In-sample and held-out scores of the configuration the cross-validation picked
    (:func:`_held_out_report`), and the nested estimate with ``--nested``."""
    o = args.objective
    index = res.best_index(o, held_out=True)
    out = _held_out_report(
        args, recs, folds, res.params_at(o, index),
        lambda f: res.params_at(o, index, int(res.held_out_pair[o][index + (f,)])))
    if res.recall_floors is not None:
        out["recall_floor"] = res.recall_floors[o]["ranking"]
    if res.one_se:
        out["ranking"] = "one_se"
        out["one_se"] = res.one_se_summary(o)
    if args.nested:
        out["nested"] = _nested_report(args, res, recs, folds)
    return out


def _held_out_report(args, recs, folds, chosen, params_of) -> dict:
    """The chosen configuration's scores in-sample (its thresholds fitted on every
    recording) and held out (each recording scored by the pipeline with
    ``params_of(fold)``, the thresholds its fold fitted on the other recordings)."""
    from ...core.pipeline import Pipeline, objectives_of

    in_sample = Pipeline(chosen, recs[0].sample_rate).evaluate(recs, args.lam)
    held, params = _score_folds(recs, folds, params_of, args.lam)
    return {"scheme": args.validate or "auto", "folds": [[recs[i].id for i in m] for m in folds],
            "thresholds": {r.id: [p.low, p.high] for r, p in zip(held, params, strict=True)},
            "chosen": {r.id: _described(p) for r, p in zip(held, params, strict=True)},
            "held_out": _part(held, objectives_of(held, chosen.frame_s, args.lam)),
            "in_sample": _part(in_sample.recordings, in_sample.objectives)}


def _described(p) -> dict:
    """What a fold chose: the searched keys and its timing method's own options."""
    from ...core.frame_model import method_options

    return {**{k: getattr(p, k) for k in KEYS}, **method_options(get_weighting(p.timing), p)}


def _nested_report(args, res, recs, folds) -> dict:
    """Each recording scored by the pipeline with the configuration and thresholds its
    outer fold's search chose without it."""
    nested = res.nested(args.objective, args.lam)
    rows, params = _score_folds(
        recs, folds, lambda f: res.params_at(args.objective, tuple(nested["choice"][f].tolist()),
                                             int(nested["pairs"][f])), args.lam)
    report = _part(rows, {k: float(nested[k]) for k in ("classification", "doa", "joint",
                                                          "joint_reg")})
    report["chosen"] = {r.id: {k: getattr(p, k) for k in KEYS}
                        for r, p in zip(rows, params, strict=True)}
    failed = [recs[i].id for f in nested["failed_folds"] for i in folds[f]]
    report["no_choice"] = failed
    if res.recall_floors is not None:
        floors = res.recall_floors[args.objective]["nested"]
        report["recall_floor"] = {recs[i].id: floors[f] for f, members in enumerate(folds) for i in members}
    if failed:
        print(f"nested: the search without {', '.join(failed)} found no configuration with an "
              f"admissible threshold pair (the F1 or recall floor out of reach on its training "
              f"recordings), so the procedure fails there: the nested objectives are +inf, and "
              f"those recordings' rows are the grid's first configuration, no choice",
              file=sys.stderr)
    return report


def _tpe_validation_report(args, res, recs, folds, space, base) -> dict:
    """The best trial's in-sample and held-out scores, each held-out recording scored
    by the pipeline with the thresholds its fold fitted on the other recordings."""
    best = res.best_params
    out = _held_out_report(args, recs, folds, best,
                           lambda f: best.replace(low=res.fold_thresholds[f][0],
                                                  high=res.fold_thresholds[f][1]))
    rule = ("the one-standard-error rule's choice among" if res.one_se is not None else "the best of")
    out["selection"] = (f"{rule} {len(res.trials)} trials by this held-out objective: "
                        f"optimistic by that choice" + ("" if args.nested else
                                                        " (--nested gives the honest estimate)"))
    if res.one_se is not None:
        out["ranking"] = "one_se"
        out["one_se"] = {**res.one_se, "counted": "trials"}
    if args.nested:
        out["nested"] = _tpe_nested_report(args, recs, folds, space, base)
    return out


def _tpe_nested_report(args, recs, folds, space, base) -> dict:
    """Each recording scored with the parameters a cross-validated TPE on the other
    recordings chose (:func:`torchdoa.tuning.tpe.nested_tpe`)."""
    from ...core.pipeline import objectives_of
    from ...tuning.tpe import nested_tpe

    chosen = nested_tpe(recs, args.objective, space, base, folds, args.lam, args.trials,
                        args.seed, args.min_f1, progress=not args.no_progress,
                        min_recall=args.min_recall, smooth_pairs=args.smooth_pairs,
                        one_se=args.rank == "one-se")
    rows, params = _score_folds(recs, folds, lambda f: chosen[f], args.lam)
    # joint_reg's frame term: the sigma-weighted mean of the frames the folds chose.
    frame = sum(r.weight * p.frame_s for r, p in zip(rows, params, strict=True)) / sum(
        r.weight for r in rows)
    report = _part(rows, objectives_of(rows, frame, args.lam))
    report["chosen"] = {r.id: params_record(p) for r, p in zip(rows, params, strict=True)}
    return report


def _gradient(args, recs, space, base):
    """Gradient tuning; with ``--validate``, one descent per fold on its training
    recordings (early stopping on every third of them), each held-out recording scored
    with its fold's result, beside the descent on all recordings (in-sample)."""
    from ...tuning.gradient import early_stopping_split, gradient_tune
    from ...tuning.validation import parse_validate

    if args.nested:
        raise ValueError("--nested works with --method grid and tpe; gradient's --validate "
                         "already scores each recording with a descent that never saw it")
    folds = parse_validate(args.validate or "none", len(recs), [r.split for r in recs])

    def tune(indices, label):
        if not folds or args.no_early_stopping:
            return gradient_tune([recs[i] for i in indices], base, args.objective, args.steps, args.lr,
                                 args.bands, args.lam, args.eval_every, not args.fixed_ear_distance,
                                 progress=not args.no_progress)
        descent, val = early_stopping_split(indices)
        res = gradient_tune([recs[i] for i in descent], base, args.objective, args.steps, args.lr,
                            args.bands, args.lam, args.eval_every, not args.fixed_ear_distance,
                            progress=not args.no_progress, validation=[recs[i] for i in val],
                            patience=args.patience)
        print(f"gradient {label}: descent on {', '.join(recs[i].id for i in descent)}, early "
              f"stopping on {', '.join(recs[i].id for i in val)}: {args.objective} "
              f"{res.start_value:.4f} -> {res.best_value:.4f} after {res.n_steps} steps", file=sys.stderr)
        return res

    res = tune(range(len(recs)), "on all recordings")
    n_eval = res.n_evaluated
    if folds:
        chosen = []
        for f, held in enumerate(folds):
            r = tune([i for i in range(len(recs)) if i not in held],
                     f"fold {f + 1}/{len(folds)} (without {', '.join(recs[i].id for i in held)})")
            chosen.append(r.best_params)
            n_eval += r.n_evaluated
        args.validation = _held_out_report(args, recs, folds, res.best_params, lambda f: chosen[f])
        args.validation["selection"] = (
            f"each fold's descent on all its training recordings, the best checkpoint on them "
            f"({args.objective}, no early stopping)" if args.no_early_stopping else
            f"each fold's descent on its training recordings, early stopping on every third of "
            f"them ({args.objective})")
    else:
        print(f"gradient: hard {args.objective} {res.start_value:.4f} at the start, "
              f"{res.best_value:.4f} after {res.n_steps} steps", file=sys.stderr)
    return res.best_params, n_eval, [(args.objective, res.best_params)]


def _tpe(args, recs, space, base):
    from ...tuning.tpe import tpe_search
    from ...tuning.validation import parse_validate

    folds = parse_validate(args.validate or "none", len(recs), [r.split for r in recs])
    if args.fallback_recall is not None:
        raise ValueError("--fallback-recall works with --method grid so far; tpe takes --min-f1, "
                         "and with --validate --min-recall, --smooth-pairs and --rank")
    if (args.min_recall > 0 or args.smooth_pairs > 0) and not folds:
        raise ValueError("--min-recall and --smooth-pairs are rules of the thresholds a "
                         "cross-validated tpe fits: they need --validate (in-sample tpe draws "
                         "its thresholds)")
    if args.nested and not folds:
        raise ValueError("--nested needs --validate (loo, kfold:K or split)")
    res = tpe_search(recs, args.objective, space, base, args.lam, args.trials, args.seed,
                     args.storage, args.study, args.batch, progress=not args.no_progress,
                     on_grid=not args.continuous, folds=folds or None, min_f1=args.min_f1,
                     until=args.until, heartbeat_s=args.heartbeat, min_recall=args.min_recall,
                     smooth_pairs=args.smooth_pairs, one_se=args.rank == "one-se")
    if folds:
        args.validation = _tpe_validation_report(args, res, recs, folds, space, base)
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
    _threshold_rule(args)
    if args.method == "track":
        return _track(args, recs, base, ds)
    if args.train_extra and args.method != "grid":
        raise ValueError("--train-extra works with --method grid and track so far")
    args.extra = extra_recordings(args.train_extra, ds, "--train-extra")
    space = load_space(args.space) if args.space else SearchSpace()
    t0 = time.perf_counter()
    args.validation = None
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
        out = _json(args, best, summary, n_eval, wall)
        if args.validation is not None:
            out["validation"] = jsonable(args.validation)
        print(json.dumps(out))
    else:
        print(f"{args.method} search, {n_eval} evaluated in {wall:.1f} s\n")
        if args.method == "grid":
            print(f"threshold pairs: F1 floor {args.min_f1:g}, recall floor {args.min_recall:g}"
                  + (f" (where none meets it, {args.fallback_recall:g})" if args.fallback_recall is not None
                     else "") + ", "
                  f"chosen by the mean over +-{args.smooth_pairs} grid steps"
                  + (f", at {args.threshold_quantiles}-quantiles of the speech ratios"
                     if args.threshold_quantiles else "")
                  + (" (--paper-thresholds: Eq. 15 as it is)" if args.min_recall or args.smooth_pairs
                     else "")
                  + (f"; configurations ranked by the mean over +-{args.smooth_framing} frame "
                     "and step grid steps" if args.smooth_framing else "")
                  + ("; the one-standard-error rule: the highest held-out F1 within one "
                     "standard error of the best" if args.rank == "one-se" and args.validation is not None
                     else "") + "\n")
        if args.method == "tpe" and args.validation is not None:
            print(f"threshold pairs fitted per fold: F1 floor {args.min_f1:g}, recall floor "
                  f"{args.min_recall:g}, chosen by the mean over +-{args.smooth_pairs} grid steps"
                  + ("; the one-standard-error rule among the trials: the highest held-out F1 "
                     "within one standard error of the best" if args.rank == "one-se" else "")
                  + "\n")
        print(_table(summary))
        if args.validation is not None:
            print(_validation_table(args.validation, args.objective))
    return 0


def _threshold_rule(args) -> None:
    """``--min-recall``, ``--smooth-pairs`` and ``--rank`` as given, else the default rule:
    the grid's, and that of a cross-validated tpe, whose thresholds are fitted as the
    grid's are (0 and ``best`` under ``--paper-thresholds`` and for the other methods)."""
    validated_tpe = args.method == "tpe" and args.validate not in (None, "none")
    robust = (args.method == "grid" or validated_tpe) and not args.paper_thresholds
    if args.paper_thresholds and (args.min_recall or args.smooth_pairs):
        raise ValueError("--paper-thresholds is --min-recall 0 --smooth-pairs 0: give one or the other")
    if args.min_recall is None:
        args.min_recall = ROBUST_MIN_RECALL if robust else 0.0
    if args.fallback_recall is not None and not 0.0 <= args.fallback_recall < args.min_recall:
        raise ValueError(f"--fallback-recall must be >= 0 and below the recall floor "
                         f"(--min-recall {args.min_recall:g}), got {args.fallback_recall:g}")
    if args.threshold_quantiles and args.smooth_pairs:
        raise ValueError("--threshold-quantiles picks among quantile pairs, whose grid "
                         "neighbours are not admissible: it takes no --smooth-pairs")
    if args.smooth_pairs is None:
        args.smooth_pairs = ROBUST_SMOOTH_PAIRS if robust and not args.threshold_quantiles else 0
    if args.smooth_pairs < 0:
        raise ValueError(f"--smooth-pairs must be >= 0, got {args.smooth_pairs}")
    if args.smooth_framing < 0 or (args.smooth_framing and args.method != "grid"):
        raise ValueError("--smooth-framing R takes R >= 0 and works with --method grid, got "
                         f"{args.smooth_framing}")
    if args.smooth_framing and args.validate == "none":
        raise ValueError("--smooth-framing smooths the cross-validated ranking: it needs "
                         "--validate loo, kfold:K or split, not none")
    in_sample = not (args.method == "grid" and args.validate != "none" or validated_tpe)
    if args.rank == "one-se" and in_sample:
        raise ValueError("--rank one-se ranks cross-validated values: it works with --method grid "
                         "and --validate loo, kfold:K, split or auto (not none), and with "
                         "--method tpe and --validate loo, kfold:K or split")
    if args.rank is None:
        args.rank = "best" if in_sample else ROBUST_RANK
    if args.threshold_quantiles and (args.method != "grid" or args.threshold_quantiles < 2):
        raise ValueError("--threshold-quantiles K takes K >= 2 and works with --method grid "
                         f"(its threshold pairs), got {args.threshold_quantiles}")


def _validation_table(v: dict, objective: str) -> str:
    ins, out = v["in_sample"], v["held_out"]
    ranked = ("chosen by the one-standard-error rule over held-out " if v.get("ranking") == "one_se"
              else "ranked best by held-out ")
    lines = [f"\nvalidation {v['scheme']} ({len(v['folds'])} folds): the configuration "
             f"{ranked}{objective}, its thresholds fitted on each fold's "
             f"training recordings (held out) or on all (in-sample)",
             "| recording | F1 in-sample | F1 held-out | RMSE in-sample (deg) | "
             "RMSE held-out (deg) | held-out thresholds |", "|---|---|---|---|---|---|"]
    for rid, h in out["recordings"].items():
        i = ins["recordings"][rid]
        lo, hi = v["thresholds"][rid]
        lines.append(f"| {rid} | {i['f1']:.3f} | {h['f1']:.3f} | {i['rmse_deg']:.2f} | "
                     f"{h['rmse_deg']:.2f} | {lo:.2f} < r < {hi:.2f} |")
    lines.append(f"| {objective} | {ins['objectives'][objective]:.4f} | "
                 f"{out['objectives'][objective]:.4f} | | | |")
    if "one_se" in v:
        r = v["one_se"]
        lines.append(f"\none-standard-error rule: best held-out {objective} {r['best_value']:.4f} "
                     f"(F1 {r['best_f1']:.3f}), standard error {r['standard_error']:.4f}; "
                     f"{r['within']} {r.get('counted', 'configurations')} within it; chosen: "
                     f"{r['chosen_value']:.4f} "
                     f"(F1 {r['chosen_f1']:.3f})")
    if "selection" in v:
        lines.append(f"\nheld out: {v['selection']}")
    if "nested" in v:
        n = v["nested"]
        lines += [f"\nnested: each recording scored with the configuration and thresholds the "
                  f"search chose without it (nested {objective} "
                  f"{n['objectives'][objective]:.4f})",
                  "| recording | F1 | RMSE (deg) | MAE (deg) | chosen without it |",
                  "|---|---|---|---|---|"]
        for rid, r in n["recordings"].items():
            c = n["chosen"][rid]
            what = ("none admissible (the grid's first)" if rid in n.get("no_choice", ()) else
                    f"{c['voice']} {c['timing']} {c['frame_s']:.2f} s step {c['step']:.2f}, "
                    f"{c['low']:.2f} < r < {c['high']:.2f}")
            if "recall_floor" in n:
                what += f" (recall floor {n['recall_floor'][rid]:g})"
            lines.append(f"| {rid} | {r['f1']:.3f} | {r['rmse_deg']:.2f} | {r['mae_deg']:.2f} | {what} |")
    return "\n".join(lines)


def params_record(p) -> dict:
    """Table 2's parameters of ``p`` and the options its timing and voice take (e.g. the
    noise estimate's), whatever searched them."""
    out = {k: getattr(p, k) for k in KEYS}
    for name in get_weighting(p.timing).options + get_selector(p.voice).options:
        value = getattr(p, name)
        out[name] = list(value) if isinstance(value, tuple) else value
    return out


def _json(args, best, summary, n_eval: int, wall: float) -> dict:
    from ...io.reports import json_number

    ev = next(e for n, _, e in summary if n == args.objective)
    params = params_record(best)
    if args.method == "gradient":
        params.update(ear_distance_m=best.ear_distance_m, phat_beta=list(best.phat_beta))
    out = {"method": args.method, "objective_name": args.objective,
           "best": {"params": params, "objective": json_number(ev.objectives[args.objective]),
                    "f1": -ev.objectives["classification"],
                    "mse": json_number(ev.objectives["doa"])},
           "n_evaluated": n_eval, "wall_s": wall}
    if args.method == "tpe" and args.validation is not None:
        out["threshold_rule"] = {"min_f1": args.min_f1, "min_recall": args.min_recall,
                                 "smooth_pairs": args.smooth_pairs, "rank": args.rank}
    if args.method == "grid":
        out["threshold_rule"] = {"min_f1": args.min_f1, "min_recall": args.min_recall,
                                 "fallback_recall": args.fallback_recall,
                                 "smooth_pairs": args.smooth_pairs,
                                 "threshold_quantiles": args.threshold_quantiles,
                                 "smooth_framing": args.smooth_framing}
        if args.validation is not None:  # a ranking of held-out values (absent in-sample)
            out["threshold_rule"]["rank"] = args.rank
    return out


def _table(summary) -> str:
    lines = ["| objective | voice | timing | frame (ms) | step | low | high | MSE | F1 | value |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, p, e in summary:
        lines.append(f"| {name} | {p.voice} | {p.timing} | {p.frame_s * 1000:.0f} | "
                     f"{p.step:.2f} | {p.low:.2f} | {p.high:.2f} | {e.objectives['doa']:.3f} | "
                     f"{-e.objectives['classification']:.3f} | {e.objectives[name]:.4f} |")
    return "\n".join(lines)


def _track(args, recs, base, ds) -> int:
    """``--method track``: :func:`~torchdoa.tuning.track.track_search`, the held-out
    (each recording under its fold's choice) and in-sample track metrics side by side."""
    from dataclasses import replace

    from ...core.tracking import weighted_track_metrics
    from ...io.dataset import example_path
    from ...tuning.track import DEFAULT_SPACE, TRACK_KEYS, load_track_space, track_search, weighted_cost
    from ...tuning.validation import parse_validate

    by_set = args.validate == "sets"
    folds = [] if by_set else parse_validate(args.validate or "auto", len(recs), [r.split for r in recs])
    space = load_track_space(args.space) if args.space else DEFAULT_SPACE
    if not args.space and get_selector(base.voice).probability:
        space = replace(space, low=None, width=None)  # p > 0.5 is a definition, not a threshold
    t0 = time.perf_counter()
    for flag, value in (("--false-weight", args.false_weight),
                        ("--front-back-weight", args.front_back_weight)):
        if not value >= 0:
            raise ValueError(f"{flag} must be >= 0, got {value}")
    extra_keys: list = []
    extra = extra_recordings(args.train_extra, ds, "--train-extra", sources=extra_keys)
    set_names: list = []
    if by_set:
        # one fold per set: the dataset's recordings, then each --train-extra set's
        if not extra:
            raise ValueError("--validate sets needs --train-extra: the dataset and each extra set "
                             "are the folds")
        home = str(args.dataset) if args.dataset is not None else str(example_path())
        set_names = [home] + [str(p) for p in args.train_extra]
        if len(set(set_names)) < len(set_names):
            raise ValueError("--validate sets: the dataset and each --train-extra must be different sets")
        # extra_keys are "path/id", the path as --train-extra gave it
        owner = [0] * len(recs) + [set_names.index(k.rsplit("/", 1)[0]) for k in extra_keys]
        folds = [[i for i, s in enumerate(owner) if s == j] for j in range(len(set_names))]
    fw, bw = args.false_weight, args.front_back_weight
    res = track_search(recs, base, space, args.candidates, folds, args.seed,
                       progress=not args.no_progress, false_weight=fw, front_back_weight=bw, extra=extra)
    wall = time.perf_counter() - t0
    best = replace(res.candidates[res.best], track=True)
    n = len(recs)
    weights = [r.weight for r in recs]
    everyone = range(n)
    # the dataset's recordings and the --train-extra ones after them, as res.metrics has them
    w_all = weights + [r.weight for r in extra]
    every = range(len(w_all))
    ins = res.in_sample()[:n]
    held = res.held_out()
    base_m = res.metrics[0][:n]
    report = {
        "method": "track", "n_evaluated": len(res.candidates), "wall_s": wall,
        "objective_name": f"track_cost (1 - coverage + {fw:g} * false_track_frac"
                          + (f" + {bw:g} * front_back_resolved)" if bw else ")"),
        "false_weight": fw, "front_back_weight": bw,
        "best": {"params": params_record(best) | track_record(best),
                 "track_cost": weighted_cost(ins, weights, everyone, fw, bw)},
        "base": {"track": weighted_track_metrics(base_m, weights),
                 "track_cost": weighted_cost(base_m, weights, everyone, fw, bw)},
        "in_sample": {"track": weighted_track_metrics(ins, weights),
                      "recordings": {r.id: m for r, m in zip(recs, ins, strict=True)}},
    }
    if extra:
        # training only: what the choice on all does on them is in-sample too
        ex = res.in_sample()[n:]
        report["train_extra"] = {"track": weighted_track_metrics(ex, [r.weight for r in extra]),
                                 "recordings": dict(zip(extra_keys, ex, strict=True))}
        # the cost the choice minimises counts the extra recordings too; the track_cost
        # beside it counts the dataset's alone, so the base can read lower there
        report["best"]["track_cost_with_extra"] = weighted_cost(res.in_sample(), w_all, every, fw, bw)
        report["base"]["track_cost_with_extra"] = weighted_cost(res.metrics[0], w_all, every, fw, bw)
    if by_set:
        # every recording is held out once, in its set's fold: the costs over all of them
        names = [r.id for r in recs] + extra_keys
        per_set = []
        for name, fold in zip(set_names, folds, strict=True):
            pick = res.chosen[fold[0]]
            chosen = res.candidates[pick]
            per_set.append({"set": name, "recordings": len(fold),
                            "base_cost": weighted_cost(res.metrics[0], w_all, fold, fw, bw),
                            "held_out_cost": weighted_cost(res.metrics[pick], w_all, fold, fw, bw),
                            "in_sample_cost": weighted_cost(res.in_sample(), w_all, fold, fw, bw),
                            "chosen": params_record(chosen) | track_record(chosen)})
        report["validation"] = {
            "scheme": "sets", "folds": set_names,
            "held_out": {"track": weighted_track_metrics(held, w_all),
                         "track_cost": weighted_cost(held, w_all, every, fw, bw),
                         "recordings": dict(zip(names, held, strict=True))},
            "base_cost": weighted_cost(res.metrics[0], w_all, every, fw, bw),
            "sets": per_set}
    elif folds:
        report["validation"] = {
            "scheme": args.validate or "auto", "folds": [[recs[i].id for i in f] for f in folds],
            "held_out": {"track": weighted_track_metrics(held, weights),
                         "track_cost": weighted_cost(held, weights, everyone, fw, bw),
                         "recordings": {r.id: m for r, m in zip(recs, held, strict=True)}},
            "chosen": {recs[r].id: params_record(res.candidates[c]) | track_record(res.candidates[c])
                       for r, c in res.chosen.items()}}
    if args.write_config:
        # the ear distance is not searched: the written file keeps the base's, or none
        from_dataset = ear_distance_from_dataset(args, ds)
        lines = [f"torchdoa optimize --method track: the best of {len(res.candidates)} candidates "
                 f"on all {len(recs)} recordings"
                 + (f" and the {len(extra)} of --train-extra" if extra else "") + " (in-sample)"
                 + (f", its other options those of {args.config}" if args.config else "") + "."]
        save_params(best, args.write_config, "\n".join(lines + ([ear_distance_note(best.ear_distance_m)]
                                                               if from_dataset else [])),
                    omit=("ear_distance_m",) if from_dataset else ())
        print(f"wrote {args.write_config}", file=sys.stderr)
    if args.plots:
        from ...io.plots import plot_track_candidates

        points = [weighted_track_metrics(m[:n], weights) for m in res.metrics]
        # the candidates' points count the dataset's recordings; so does a held-out point,
        # which --validate sets (held out over every set) does not give
        held_w = report["validation"]["held_out"]["track"] if folds and not by_set else None
        path = plot_track_candidates(points, res.best, held_w, Path(args.plots) / "track_candidates.png")
        print(f"wrote {path}", file=sys.stderr)
    if args.json:
        print(json.dumps(jsonable(report)))
        return 0
    print(f"track search, {len(res.candidates)} candidates in {wall:.1f} s\n")
    cols = " | ".join(TRACK_KEYS)
    lines = [f"| recording | weight | {cols} | held out: {cols} |",
             "|---|---|" + "---|" * 2 * len(TRACK_KEYS)]
    blank = " | ".join("" for _ in TRACK_KEYS)
    for i, rec in enumerate(recs):
        a = " | ".join(f"{ins[i][k]:.3f}" for k in TRACK_KEYS)
        b = " | ".join(f"{held[i][k]:.3f}" for k in TRACK_KEYS) if folds else blank
        lines.append(f"| {rec.id} | {rec.weight:g} | {a} | {b} |")
    wi = report["in_sample"]["track"]
    a = " | ".join(f"{wi[k]:.3f}" for k in TRACK_KEYS)
    b = " | ".join(f"{report['validation']['held_out']['track'][k]:.3f}" for k in TRACK_KEYS) if folds \
        else blank
    lines.append(f"| sigma-weighted | | {a} | {b} |")
    print("in-sample (chosen on all recordings) and held out (each recording under the choice "
          "of the fold without it)")
    print("\n".join(lines))
    c = report["best"]["params"]
    print(f"\nchosen on all: {c['voice']} {c['timing']} {c['frame_s']:.2f} s step {c['step']:.2f}, "
          f"{c['low']:.2f} < r < {c['high']:.2f}; "
          + ", ".join(f"{k} {v:.3g}" for k, v in c.items() if k.startswith("track_")))
    base_cost = report["base"]["track_cost"]
    print(f"track_cost: --config's {base_cost:.3f}, chosen in-sample {report['best']['track_cost']:.3f}"
          + (f", held out {report['validation']['held_out']['track_cost']:.3f}" if folds and not by_set
             else ""))
    if extra:
        print(f"track_cost with the --train-extra recordings (what the choice minimises): --config's "
              f"{report['base']['track_cost_with_extra']:.3f}, chosen "
              f"{report['best']['track_cost_with_extra']:.3f}")
    if by_set:
        v = report["validation"]
        print("\nleave one set out: each set scored under the choice made on the others\n"
              "| set | recordings | --config's | held out | chosen on all (in-sample) |\n"
              "|---|---|---|---|---|")
        for s in v["sets"]:
            print(f"| {s['set']} | {s['recordings']} | {s['base_cost']:.3f} | {s['held_out_cost']:.3f} | "
                  f"{s['in_sample_cost']:.3f} |")
        print(f"| all | {len(held)} | {v['base_cost']:.3f} | {v['held_out']['track_cost']:.3f} | "
              f"{report['best']['track_cost_with_extra']:.3f} |")
    return 0


def track_record(p) -> dict:
    """The tracker's fields of ``p``."""
    from dataclasses import fields

    return {f.name: getattr(p, f.name) for f in fields(p) if f.name.startswith("track")}
