"""Whether the turns a closed-loop set made (``torchdoa simulate --follow-turns CONFIG``)
are the ones its tracker asks for on the audio as finally rendered.

The loop finds each request on the render before the turn and then renders the scene
again with the turn, which moves the audio before it a little (the talker's diffuse tail).
This runs CONFIG's pipeline and tracker over each scene of the final sets and counts, per
set, the turns made and those whose frame (the turn's start less the reaction time) still
asks for the same turn.

    python benchmarks/closed_loop_check.py loop300/ loop301/ --config configs/robot_noise.toml
"""
import argparse
import sys
from pathlib import Path

import torch


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sets", nargs="+", type=Path, help="closed-loop datasets")
    ap.add_argument("--config", type=Path, required=True,
                    help="the --follow-turns CONFIG they were made with")
    ap.add_argument("--reaction", type=float, default=0.5, help="their --reaction (default 0.5)")
    args = ap.parse_args()
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track
    from torchdoa.experiments.closed_loop import turns_in_notes
    from torchdoa.io.config import load_params
    from torchdoa.io.dataset import load_dataset

    torch.set_num_threads(1)
    print("| set | scenes | scenes with turns made | turns made | of them asked for on the final audio |")
    print("|---|---|---|---|---|")
    totals = [0, 0, 0, 0]
    for path in args.sets:
        ds = load_dataset(path)
        params = load_params(args.config, ds.ear_distance_m)
        pipe = Pipeline(params, ds.sample_rate)
        with_turns = made = asked = 0
        for rec in ds.recordings:
            turns = turns_in_notes(rec.notes)
            if not turns:
                continue
            with_turns += 1
            made += len(turns)
            track = pipe.estimate(rec.audio)
            cols = recording_track(track, rec, params)
            times = track.times.double()
            for angle, start in turns:
                i = int(torch.argmin((times - (start - args.reaction)).abs()))
                asked += int(float(cols[i, 5]) == angle)
        print(f"| {path.name} | {len(ds.recordings)} | {with_turns} | {made} | {asked} |", flush=True)
        for k, v in enumerate((len(ds.recordings), with_turns, made, asked)):
            totals[k] += v
    print(f"| all | {totals[0]} | {totals[1]} | {totals[2]} | {totals[3]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
