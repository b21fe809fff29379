"""``torchdoa confidence``: is the confidence of each estimate calibrated, held out?"""
import json
import sys
from dataclasses import asdict
from pathlib import Path

from .parser import load_dataset_arg, resolve_params

NAME = "confidence"
HELP = "held-out DOA error per confidence decile and per confidence gate"
EXAMPLE = "torchdoa confidence ../shared/data/kemar-dev --config configs/paper_best.toml --plot conf.png"
PARENTS = ("params", "dataset", "json")


def add_arguments(p) -> None:
    p.add_argument("--bins", type=int, default=10, help="confidence bins (10: deciles)")
    p.add_argument("--plot", type=Path, help="PNG of the error per decile and per gate")


def run(args) -> int:
    from ...experiments.confidence import ERROR_HEADER, GATE_KEEP, confidence_report
    from ...io.reports import jsonable

    ds = load_dataset_arg(args)
    params = resolve_params(args, ds)
    recs = ds.split(args.split)
    report = confidence_report(recs, params, args.bins)
    if args.json:
        print(json.dumps({"deciles": [jsonable(asdict(r)) for r in report.deciles],
                          "gates": [jsonable(asdict(r)) for r in report.gates],
                          "keep": list(GATE_KEEP),
                          "per_recording_rmse_deg": jsonable(report.per_recording)}))
    else:
        print(f"dataset {ds.name}, split {args.split}, timing {params.timing}, "
              f"{params.frame_s:g} s frames: every labelled speech frame, leave-one-recording-out "
              "(bin edges and gate thresholds from the other recordings)")
        print(ERROR_HEADER)
        print("\n".join(r.markdown() for r in report.deciles + report.gates))
        print("\nRMSE (deg) per held-out recording, keeping " +
              ", ".join(f"{k:.0%}" for k in GATE_KEEP) + ":")
        for rid, vs in report.per_recording.items():
            print(f"  {rid}: " + "  ".join(f"{v:6.2f}" for v in vs))
    if args.plot:
        from ...io.plots import plot_confidence

        print(f"wrote {plot_confidence(report, args.plot, ds.name)}", file=sys.stderr)
    return 0
