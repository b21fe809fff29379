"""``torchdoa export``: the streaming module as one TorchScript or pt2 file."""
import sys
from pathlib import Path

from .parser import resolve_params

NAME = "export"
HELP = "write the streaming module to one file"
EXAMPLE = "torchdoa export --config configs/paper_best.toml -o doa.ts"
PARENTS = ("params",)


def add_arguments(p) -> None:
    p.add_argument("-o", "--output", type=Path, required=True, help="e.g. doa.ts or doa.pt2")
    p.add_argument("--format", choices=["torchscript", "pt2"], default="torchscript")
    p.add_argument("--sample-rate", type=int, default=16000)
    p.add_argument("--track", action="store_true",
                   help="torchscript: the stream with the talker tracker after it: "
                        "forward(chunk, yaw) -> (rows, track rows); pt2: the tracker's "
                        "per-frame step alone (forward(time, azimuth, weight, good, yaw, "
                        "*state)), to follow the pt2 stream")


def run(args) -> int:
    from ...core.streaming import save_stream

    params = resolve_params(args)
    if args.track:
        from ...core.tracking import save_tracking_stream

        if args.format == "pt2":
            from ...core.tracking import save_tracker_program

            path = save_tracker_program(params, args.output)
            print(f"wrote the talker tracker's per-frame step as a pt2 program to {path}", file=sys.stderr)
            return 0
        path = save_tracking_stream(params, args.output, args.sample_rate)
        print(f"wrote torchscript streaming module with the talker tracker to {path}"
              f"{_stages_note(params.stream_stages - 1)}", file=sys.stderr)
        return 0
    path = save_stream(params, args.output, args.sample_rate, args.format)
    print(f"wrote {args.format} streaming module to {path} ({params.to_dict()}, "
          f"{args.sample_rate} Hz){_stages_note(min(params.stream_stages, 2) - 1)}", file=sys.stderr)
    return 0


def _stages_note(calls: int) -> str:
    """What ``stream_stages`` means to the module's caller: its rows ``calls`` late."""
    if calls == 0:
        return ""
    return (f"; stream_stages: a frame's rows come {calls} call(s) after the chunk that completes "
            "it, and flush() returns the last ones at the end of a stream")
