"""``torchdoa train-selector``: train the learned frame selector on labelled recordings."""
import sys
from pathlib import Path

from .parser import load_dataset_arg, number_list, resolve_params

NAME = "train-selector"
HELP = "train the learned frame selector"
EXAMPLE = "torchdoa train-selector ../shared/data/kemar-dev -o selector.pt"
PARENTS = ("params", "dataset", "progress")


def add_arguments(p) -> None:
    p.add_argument("-o", "--output", type=Path, required=True, help="model file, e.g. selector.pt")
    p.add_argument("--frames", default="0.1,0.15,0.2,0.34", help="frame sizes in s")
    p.add_argument("--steps", default="0.5", help="step sizes to train on")
    p.add_argument("--tolerance", type=float, default=5.0,
                   help="a frame's DOA is good within this many degrees")
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    import torch

    from ...selectors.learned import save_selector
    from ...tuning.selector_training import selector_dataset, train_selector

    ds = load_dataset_arg(args)
    base = resolve_params(args, ds)
    recs = ds.split(args.split)
    frames = number_list(args.frames, "--frames")
    steps = number_list(args.steps, "--steps")
    parts = [selector_dataset(recs, base.replace(step=st), frames, args.tolerance,
                              progress=not args.no_progress) for st in steps]
    x = torch.cat([d.features for d in parts])
    y = torch.cat([d.targets for d in parts])
    sel = train_selector(x, y, epochs=args.epochs, seed=args.seed, sample_rate=recs[0].sample_rate)
    meta = {"dataset": ds.name, "split": args.split, "frames_s": frames, "steps": steps,
            "tolerance_deg": args.tolerance, "epochs": args.epochs, "seed": args.seed,
            "history_s": base.history_s, "timing": base.timing, "n_frames": int(y.numel()),
            "positive_fraction": float(y.mean())}
    save_selector(sel, args.output, meta)
    n_params = sum(p.numel() for p in sel.net.parameters())
    print(f"wrote {args.output}: {n_params} parameters, trained on {y.numel()} frames "
          f"({float(y.mean()):.1%} good)", file=sys.stderr)
    return 0
