"""``torchdoa simulate``: labelled binaural datasets from measured HRIRs, rooms, talkers
who move, heads that turn and the robot's own noise."""
import sys
import time
from pathlib import Path

NAME = "simulate"
HELP = "render a labelled dataset (rooms, moving talkers, head turns, ego-noise)"
EXAMPLE = ("torchdoa simulate --hrir HEAD.sofa --speech voices/ --noise ../shared/data/kemar-dev "
           "--config configs/simulate/table1.toml --scenes 100 --seed 1 -o sim/")
PARENTS = ("progress",)


def add_arguments(p) -> None:
    p.add_argument("-o", "--output", type=Path, required=True, help="dataset folder to write")
    p.add_argument("--example", action="store_true",
                   help="3 recordings of 30 s from the shipped material (one with a talker "
                        "behind the head and a head turn); takes no other material")
    p.add_argument("--hrir", type=Path, help="AES69 SOFA file of the head (default: MIT KEMAR, shipped)")
    p.add_argument("--speech", type=Path,
                   help="folder of speech recordings, one subfolder per talker (default: the "
                        "two shipped talkers)")
    p.add_argument("--noise", type=Path,
                   help="folder of noise recordings, or a labelled dataset whose label gaps are "
                        "used, for the robot's motors (default: synthetic servos)")
    p.add_argument("--config", type=Path, help="scene distribution TOML (configs/simulate/*.toml)")
    p.add_argument("--scenes", type=int, default=8, help="recordings to render (default 8)")
    p.add_argument("--seed", type=int, default=0,
                   help="the same seed, config and sample rate give the same scenes (default 0)")
    p.add_argument("--sample-rate", type=int, default=16000,
                   help="Hz (default 16000); the noises are drawn sample by sample, so another "
                        "rate with the same seed draws other scenes, not the same ones resampled "
                        "(for those: evaluate --resample)")
    p.add_argument("--follow-turns", type=Path, metavar="CONFIG",
                   help="close the loop: after each scene's first scripted head turn, the head "
                        "makes the turns this config's tracker asks for (turn_request_deg), each "
                        "rendered from then on (the ear distance the head's unless CONFIG sets one)")
    p.add_argument("--reaction", type=float, default=0.5, metavar="S",
                   help="--follow-turns: seconds from the frame that asks to the turn's start (default 0.5)")
    p.add_argument("--max-turns", type=int, default=3,
                   help="--follow-turns: turns asked for that the head makes, at most, per scene (default 3)")


def run(args) -> int:
    from ...simulation.scene import EXAMPLE as EXAMPLE_SCENES
    from ...simulation.scene import SceneConfig, load_material, simulate_dataset

    if args.example:
        given = [f"--{k.replace('_', '-')}" for k in ("hrir", "speech", "noise", "config")
                 if getattr(args, k) is not None]
        if given:
            raise ValueError(f"--example takes no material of its own ({', '.join(given)})")
        cfg = SceneConfig.from_dict(EXAMPLE_SCENES, "example")
        scenes = len(EXAMPLE_SCENES["conditions"])
    else:
        cfg = SceneConfig.from_toml(args.config) if args.config else SceneConfig.from_dict({})
        scenes = args.scenes
    if scenes <= 0:
        raise ValueError(f"--scenes must be positive, got {scenes}")
    if args.output.exists() and any(args.output.iterdir()):
        raise ValueError(f"{args.output} exists and is not empty")
    cfg.sections["dataset"]["sample_rate"] = args.sample_rate
    if args.reaction < 0 or args.max_turns < 0:
        raise ValueError(f"--reaction and --max-turns must be >= 0, got {args.reaction}, {args.max_turns}")
    material = load_material(args.hrir, args.speech, args.noise, args.sample_rate)
    scene = None
    if args.follow_turns is not None:
        from ...experiments.closed_loop import follow_turn_requests
        from ...io.config import load_params

        follow = load_params(args.follow_turns, material.hrirs.ear_distance_m)

        def scene(cfg, material, index, seed):
            return follow_turn_requests(cfg, material, index, seed, follow, reaction_s=args.reaction,
                                        max_turns=args.max_turns)[0]
    start = time.perf_counter()
    ds = simulate_dataset(cfg, material, scenes, args.seed, args.output,
                          progress=not args.no_progress, scene=scene)
    wall = time.perf_counter() - start
    audio_s = sum(r.duration_s for r in ds.recordings)
    print(f"wrote {len(ds.recordings)} recordings ({audio_s:.0f} s of audio, {audio_s / wall:.1f} s "
          f"per second of wall time) to {args.output}", file=sys.stderr)
    for r in ds.recordings:
        print(f"{r.id}  weight {r.weight:g}  {r.notes}")
    return 0
