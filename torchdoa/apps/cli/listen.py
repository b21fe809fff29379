"""``torchdoa listen``: live DOA from a two-channel input (or a replayed file)."""
import sys
from pathlib import Path

from .parser import resolve_params

NAME = "listen"
HELP = "live DOA from a 2-channel input"
EXAMPLE = "torchdoa listen --file REC.flac --realtime --jsonl"
PARENTS = ("params",)


def add_arguments(p) -> None:
    p.add_argument("--device", help="input device name or index (default: the system's)")
    p.add_argument("--file", type=Path, help="replay a recording through the same loop")
    p.add_argument("--realtime", action="store_true", help="replay --file at real-time pace")
    p.add_argument("--jsonl", action="store_true", help="one JSON object per good frame")
    p.add_argument("--duration", type=float, help="stop after this many seconds of audio")
    p.add_argument("--sample-rate", type=int, default=16000)


def run(args) -> int:
    from ...core.streaming import StreamingDOA
    from ..live import listen

    if args.realtime and args.file is None:
        raise ValueError("--realtime replays a file: give --file REC")
    device = int(args.device) if args.device is not None and args.device.isdigit() else args.device
    module = StreamingDOA(resolve_params(args), args.sample_rate)
    stats = listen(module, device=device, file=args.file, realtime=args.realtime,
                   jsonl=args.jsonl, duration_s=args.duration)
    print(f"stopped after {stats.samples / args.sample_rate:.2f} s of audio: {stats.frames} "
          f"frames, {stats.good} good, {stats.dropped} blocks dropped", file=sys.stderr)
    return 0
