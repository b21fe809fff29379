"""``torchdoa latency``: onset-to-DOA latency by streaming, as the paper's Fig. 18."""
import json
import sys
from pathlib import Path

from .parser import load_dataset_arg, number_list, resolve_params

NAME = "latency"
HELP = "onset-to-DOA latency by streaming (the paper's Fig. 18)"
EXAMPLE = "torchdoa latency ../shared/data/kemar-dev --held-out --plot fig18.png"
PARENTS = ("params", "dataset", "json")


def add_arguments(p) -> None:
    p.add_argument("--frames", default="0.35,0.45,0.6", help="frame sizes in s, comma-separated")
    p.add_argument("--chunk", type=float, default=0.01, help="chunk length in s")
    p.add_argument("--tolerance", type=float, default=20.0, help="DOA tolerance in degrees")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the robot's budget)")
    p.add_argument("--held-out", action="store_true",
                   help="stream each recording with the thresholds fitted (objective joint) "
                        "on the other recordings at each frame size")
    p.add_argument("--plot", type=Path, help="PNG like the paper's Fig. 18")


def run(args) -> int:
    import torch

    from ...experiments.latency import LATENCY_HEADER, latency_table
    from ...io.reports import jsonable

    ds = load_dataset_arg(args)
    base = resolve_params(args, ds)
    frames = number_list(args.frames, "--frames")
    torch.set_num_threads(args.threads)
    recs = ds.split(args.split)
    rows = latency_table(recs, base, frames, args.chunk, args.tolerance,
                         progress=lambda msg: print(msg, file=sys.stderr),
                         held_out=args.held_out)
    if args.json:
        print(json.dumps({"chunk_s": args.chunk, "tolerance_deg": args.tolerance,
                          "rows": [jsonable(vars(r)) for r in rows]}))
    else:
        print(f"dataset {ds.name}, split {args.split}, {args.chunk * 1e3:g} ms chunks, "
              f"DOA within {args.tolerance:g} deg, TorchScript, {args.threads} thread(s)")
        print(LATENCY_HEADER)
        print("\n".join(r.markdown() for r in rows))
        for r in rows:
            if r.thresholds:
                print(f"held-out thresholds at {r.frame_s:.2f} s: "
                      f"{r.thresholds_text([rec.id for rec in recs])}")
    if args.plot:
        from ...io.plots import plot_latency

        print(f"wrote {plot_latency(rows, args.plot)}", file=sys.stderr)
    return 0
