"""One recording's track frame by frame, with the two beliefs that choose its side: the
tracker's own front probability (its belief's mass in front of the head) beside the side
filter's odds (``track_side_walk_deg_s``), and the labels' talker at each frame.

The track's ``p_front`` column is one of the two, or (``track_side_own``) their product;
this shows which said what, where a front-back confusion began. Columns: time, yaw, the
frame's reading and whether it was selected, the labels' talker relative to the head
(blank outside speech) and whether the frame counts for ``front_back_resolved``, the
track's azimuth and ``p_front``, the tracker's own front probability, the side filter's
odds at the track, and the mass of the belief's speed-0 row (the still mode, if any).

    python benchmarks/side_trace.py FB305 s002 --config configs/robot_noise.toml --from 37 --to 45
"""
import argparse
import math
from pathlib import Path

import torch


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("recording", help="the recording's id in the dataset")
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--from", dest="t0", type=float, default=0.0, help="first time shown, s")
    ap.add_argument("--to", dest="t1", type=float, default=math.inf, help="last time shown, s")
    args = ap.parse_args()
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import (
        TalkerTracker,
        measurement_weight,
        track_confidence_and_yaw,
        track_reference,
    )
    from torchdoa.functional.tracking import bin_centres, side_odds, track_summary
    from torchdoa.io.config import load_params
    from torchdoa.io.dataset import load_dataset

    torch.set_num_threads(1)
    ds = load_dataset(args.dataset)
    recs = {r.id: r for r in ds.recordings}
    if args.recording not in recs:
        raise SystemExit(f"side_trace.py: no recording {args.recording!r} in {args.dataset} "
                         f"(it has {', '.join(sorted(recs))})")
    rec = recs[args.recording]
    params = load_params(args.config, ds.ear_distance_m)
    track = Pipeline(params, rec.sample_rate).estimate(rec.audio)
    conf, yaw_deg = track_confidence_and_yaw(track, rec)
    ref = track_reference(track.times, rec)
    counted = ref["resolved"] if ref["resolved"] is not None else torch.zeros_like(ref["speech"])
    tracker = TalkerTracker(params)
    state = tracker.initial_state()
    weight = measurement_weight(conf)
    yaw = torch.deg2rad(yaw_deg.double())
    grid = bin_centres(state[0].shape[-1])
    kappa = torch.tensor(1.0 / math.radians(params.track_meas_std_deg) ** 2, dtype=torch.float64)
    print("| t (s) | yaw | reading | selected | talker | counted | track | p_front | own | side "
          "| still row |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i in range(track.times.numel()):
        heard = None if track.speech is None else track.speech[i].bool()
        out, state = tracker(track.times[i].double(), track.azimuth[i].double(), weight[i],
                             track.good[i].bool(), yaw[i], state, heard)
        t = float(track.times[i])
        if not args.t0 <= t <= args.t1:
            continue
        az, _, own = track_summary(state[0].sum(-2), grid, yaw[i])
        side = side_odds(state[11], az, yaw[i], grid, kappa) if params.track_side_walk_deg_s > 0 else None
        rows = state[0].sum(-1)
        talker = f"{math.degrees(float(ref['truth'][i])):.1f}" if bool(ref["speech"][i]) else ""
        print(f"| {t:.2f} | {float(yaw_deg[i]):.1f} | {math.degrees(float(track.azimuth[i])):.1f} "
              f"| {int(track.good[i])} | {talker} | {int(counted[i])} | {float(out[0]):.1f} "
              f"| {float(out[3]):.2f} "
              f"| {float(own):.2f} | {'' if side is None else f'{float(side):.2f}'} "
              f"| {float(rows[rows.numel() // 2]):.2f} |")


if __name__ == "__main__":
    main()
