"""``torchdoa train-weighting``: train learned_phat's band-weighting network on
labelled recordings (and their mixtures with each other's noise). With ``--band-floor F``
the network is trained with the floor in place, the floor it will run under (the
written config keeps it)."""
import json
import math
import sys
from pathlib import Path

from .parser import extra_recordings, load_dataset_arg, number_list, resolve_params

NAME = "train-weighting"
HELP = "train the learned time-frequency weighting of GCC-PHAT (learned_phat)"
EXAMPLE = ("torchdoa train-weighting ../shared/data/kemar-dev -o weighting.pt "
           "--holdout r05 --write-config learned.toml")
PARENTS = ("params", "dataset", "json", "progress")


def add_arguments(p) -> None:
    p.add_argument("-o", "--output", type=Path, required=True, help="model file, e.g. weighting.pt")
    p.add_argument("--frames", default="0.2,0.34,0.55", help="frame sizes in s to train on")
    p.add_argument("--snrs", default="0,10",
                   help="SNRs in dB of the mixtures with the other recordings' noise (empty: none)")
    p.add_argument("--steps", type=int, default=400, help="Adam steps of 256 frames")
    p.add_argument("--hidden", type=int, default=48, help="hidden units of the per-band MLP")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phat-regret", type=float, default=0.0, metavar="MU",
                   help="add MU times each frame's excess over plain PHAT's loss to the "
                        "training loss, so the network does no worse than PHAT where PHAT "
                        "finds the talker (default 0)")
    p.add_argument("--no-early-stopping", action="store_true",
                   help="train on every recording, no checkpoint chosen on every third")
    p.add_argument("--holdout", help="recording ids left out of the training and reported as "
                                     "held out (comma-separated)")
    p.add_argument("--extra", action="append", type=Path, metavar="DATASET",
                   help="a dataset trained on as well, never choosing the checkpoint nor "
                        "reported (e.g. torchdoa simulate --config "
                        "configs/simulate/weighting_training.toml; repeatable)")
    p.add_argument("--plot", type=Path, help="PNG of each recording's mean band weight over "
                                             "its speech frames against frequency")
    p.add_argument("--write-config", type=Path,
                   help="a config with timing learned_phat, this model and the noise options")


def run(args) -> int:
    import torch

    from ...io.config import save_params
    from ...tuning.weighting_training import (
        band_weights_floored,
        fit_weighting,
        frame_errors,
        weighting_dataset,
    )
    from ...weightings.learned_phat import save_weighting

    ds = load_dataset_arg(args)
    base = resolve_params(args, ds)
    recs = ds.split(args.split)
    frames = number_list(args.frames, "--frames")
    snrs = number_list(args.snrs, "--snrs") if args.snrs.strip() else []
    held = {h.strip() for h in (args.holdout or "").split(",") if h.strip()}
    unknown = held - {r.id for r in recs}
    if unknown:
        raise ValueError(f"--holdout names recordings not in the dataset: {sorted(unknown)}")
    train = [r for r in recs if r.id not in held]
    if len(train) < (1 if args.no_early_stopping else 2):
        raise ValueError("train-weighting needs at least 2 training recordings (1 with "
                         "--no-early-stopping)")
    extra = extra_recordings(args.extra, ds, "--extra")
    net = fit_weighting(train, base, frames, snrs,
                        steps=args.steps, hidden=args.hidden, seed=args.seed,
                        early_stopping=not args.no_early_stopping, extra=extra,
                        band_floor=base.band_floor, progress=not args.no_progress,
                        phat_regret=args.phat_regret, floor_snr=base.band_floor_snr)
    meta = {"dataset": ds.name, "split": args.split, "recordings": [r.id for r in train],
            "extra": [str(e) for e in args.extra or []],
            "extra_recordings": len(extra),
            "frames_s": frames, "snrs_db": snrs, "steps": args.steps, "hidden": args.hidden,
            "seed": args.seed, "early_stopping": not args.no_early_stopping,
            "noise_tc_s": base.noise_tc_s, "noise_window_s": base.noise_window_s,
            "noise_margin": base.noise_margin, "band_floor": base.band_floor,
            "band_floor_snr": base.band_floor_snr,
            "phat_regret": args.phat_regret,
            "ear_distance_m": base.ear_distance_m}
    save_weighting(net, args.output, meta)
    rows, curves = [], {}
    for rec in recs:
        for frame_s in frames:
            data = weighting_dataset([rec], base, [frame_s], snrs_db=(), step=base.step)
            if len(data) == 0:
                continue
            fs = rec.sample_rate
            if frame_s == frames[0]:
                with torch.no_grad():
                    curves[f"{rec.id}" + (" (held out)" if rec.id in held else "")] = \
                        band_weights_floored(net, data.features, base.band_floor,
                                             base.band_floor_snr).mean(0).numpy()
            phat = frame_errors(None, data, base, fs)
            learned = frame_errors(net, data, base, fs)
            rows.append({"recording": rec.id, "frame_s": frame_s,
                         "split": "held out" if rec.id in held else "in sample",
                         "speech_frames": len(data),
                         "mae_phat_deg": math.degrees(float(phat.mean())),
                         "mae_learned_deg": math.degrees(float(learned.mean())),
                         "median_phat_deg": math.degrees(float(phat.median())),
                         "median_learned_deg": math.degrees(float(learned.median()))})
    if args.plot and curves:
        from ...io.plots import plot_band_weights

        bands = net.bands
        freq = (torch.arange(bands) + 0.5).numpy() * recs[0].sample_rate / (2 * bands)
        path = plot_band_weights(freq, curves, args.plot,
                                 f"learned_phat band weights, {frames[0]:g} s frames")
        print(f"wrote {path}", file=sys.stderr)
    if args.write_config:
        params = base.replace(timing="learned_phat", weighting_model=str(args.output.resolve()))
        save_params(params, args.write_config,
                    f"learned_phat with {args.output.name}, trained by torchdoa train-weighting "
                    f"on {ds.name} ({', '.join(meta['recordings'])})")
    n_params = sum(p.numel() for p in net.net.parameters())
    if args.json:
        print(json.dumps({"model": str(args.output), "parameters": n_params, "meta": meta,
                          "recordings": rows}))
    else:
        print(f"every labelled speech frame at step {base.step:g}, MAE / median error (deg); "
              f"'in sample': the network was trained on the recording")
        print("| recording | frame (s) | split | frames | PHAT | learned_phat |\n|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['recording']} | {r['frame_s']:.2f} | {r['split']} | {r['speech_frames']} | "
                  f"{r['mae_phat_deg']:.2f} / {r['median_phat_deg']:.2f} | "
                  f"{r['mae_learned_deg']:.2f} / {r['median_learned_deg']:.2f} |")
    print(f"wrote {args.output}: {n_params} parameters"
          + (f", and {args.write_config}" if args.write_config else ""), file=sys.stderr)
    return 0
