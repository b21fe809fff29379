"""``torchdoa estimate``: the per-frame DOA track of one recording."""
import sys
from pathlib import Path

from .parser import resolve_params

NAME = "estimate"
HELP = "per-frame DOA track of a recording"
EXAMPLE = "torchdoa estimate REC.flac --labels REC.csv --out track.csv --plot track.png"
PARENTS = ("params",)


def add_arguments(p) -> None:
    p.add_argument("recording", type=Path)
    p.add_argument("--labels", type=Path, help="label CSV: score the track, draw the truth")
    p.add_argument("--out", type=Path, help="track CSV (default: standard output)")
    p.add_argument("--plot", type=Path, help="PNG like the paper's Fig. 14 (with --track: the track "
                   "and its band, and a panel of p_front and the head's yaw)")
    p.add_argument("--resample", type=int, help="resample the recording to this rate")
    p.add_argument("--track", action="store_true",
                   help="add the talker tracker's columns (track_azimuth_deg, track_std_deg, "
                        "track_id, p_front, active); the yaw from REC.yaw.csv beside the audio")
    p.add_argument("--yaw", type=Path, help="--track: the head's yaw CSV (time_s,yaw_deg)")


def run(args) -> int:
    from ...core.pipeline import Pipeline, score_track
    from ...io.dataset import Recording, read_audio, read_labels, read_yaw, yaw_path

    audio, rate = read_audio(args.recording, resample_to=args.resample)
    params = resolve_params(args)
    track = Pipeline(params, rate).estimate(audio)
    labels = read_labels(args.labels) if args.labels else None
    talker = yaw = None
    if args.track or params.track:
        from ...core.tracking import TRACK_COLUMNS, recording_track

        yaw_file = args.yaw or yaw_path(args.recording)
        if args.yaw is not None and not args.yaw.is_file():
            raise ValueError(f"no yaw file {args.yaw}")
        yaw = read_yaw(yaw_file).at(track.times) if Path(yaw_file).is_file() else None
        talker = recording_track(track, None, params, yaw)
        track.extra = dict(zip(TRACK_COLUMNS, talker.unbind(1), strict=True))
    elif args.yaw is not None:
        raise ValueError("--yaw is for --track")
    if args.out is None:
        track.write_csv(sys.stdout)
    else:
        track.write_csv(args.out)
        print(f"wrote {len(track)} frames to {args.out}", file=sys.stderr)
    if labels is not None:
        res = score_track(track, Recording(Path(args.recording).stem, audio, rate, labels))
        print(f"f1 {res.f1:.3f}  precision {res.precision:.3f}  recall {res.recall:.3f}  "
              f"mse {res.mse:.4f} rad^2  mae {res.mae_deg:.2f} deg", file=sys.stderr)
    if args.plot:
        from ...io.plots import plot_track

        plot_track(track, args.plot, labels, title=Path(args.recording).name, talker=talker,
                   yaw_deg=yaw)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0
