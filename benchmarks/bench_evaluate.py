"""One parameter set (the paper's best) over kemar-dev's recordings, already in memory:
the batched pipeline (torchdoa.pipeline.Pipeline.evaluate) against a per-frame loop.

This is the cost of one TPE trial.

    python benchmarks/bench_evaluate.py [--dataset ../shared/data/kemar-dev]
"""
import argparse
import time
from pathlib import Path

import numpy as np
import torch
from loop_reference import band_kernels, dtft_bands, frame_loop, padded_bands

from torchdoa.config import Params
from torchdoa.dataset import load_dataset
from torchdoa.framing import frame_geometry, frame_times
from torchdoa.itd import max_lag
from torchdoa.pipeline import Pipeline

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "kemar-dev"


LOOPS = {"closed_form": band_kernels, "dtft": dtft_bands, "dtft_fft": padded_bands}
LOOP_NAMES = {"dtft": "DTFT matrix at 0.25 Hz", "dtft_fft": "DTFT by padded FFT",
              "closed_form": "closed-form SRMR"}


def loop_evaluate(recs, p: Params, fs: int, srmr: str = "closed_form"):
    """Per-frame loop over every recording (``srmr`` as in
    :func:`loop_reference.frame_loop`), then the same metrics in numpy."""
    L, H = frame_geometry(p.frame_s, p.step, fs)
    K = max_lag(p.ear_distance_m, fs)
    kern = LOOPS[srmr](L, fs)
    num = den = 0.0
    for rec in recs:
        out = frame_loop(rec.audio.double().numpy(), fs, L, H, K, p.ear_distance_m,
                         low=p.low, high=p.high, kernels=kern, srmr=srmr)
        t = frame_times(len(out), L, H, fs).numpy()
        lab = np.array(rec.labels.rows())
        speech = np.zeros(len(t), bool)
        truth = np.zeros(len(t))
        for s, e, a0, a1 in lab:
            m = (t >= s) & (t < e)
            speech |= m
            truth[m] = np.deg2rad(a0 + (t[m] - s) / (e - s) * (a1 - a0))
        good = out[:, 3].astype(bool)
        hit = good & speech
        f1 = 2 * hit.sum() / (good.sum() + speech.sum())
        mse = np.mean((out[hit, 1] - truth[hit]) ** 2) if hit.any() else np.inf
        num += rec.weight * mse / f1
        den += rec.weight
    return num / den


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=str(DEFAULT))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    torch.set_flush_denormal(True)  # as the command line does
    ds = load_dataset(args.dataset)
    recs = ds.split("train")
    seconds = sum(r.duration_s for r in recs)
    p = Params(ear_distance_m=ds.ear_distance_m or 0.18)
    loops = {}
    for srmr in ("dtft", "dtft_fft", "closed_form"):
        t = time.perf_counter()
        joint = loop_evaluate(recs, p, ds.sample_rate, srmr)
        loops[srmr] = (time.perf_counter() - t, joint)
    print(f"{len(recs)} recordings, {seconds:.0f} s, paper_best (srmr, phat, 0.34 s, step 0.9), "
          f"D = {p.ear_distance_m}\n")
    print("| threads | batched evaluate (s) | " + " | ".join(
        f"loop, {LOOP_NAMES[k]} (s) | speed-up" for k in loops) + " | joint, batched | "
        + " | ".join(f"joint, {LOOP_NAMES[k]}" for k in loops) + " |")
    print("|---" * (3 + 3 * len(loops)) + "|")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        Pipeline(p, ds.sample_rate).evaluate(recs)
        best = np.inf
        for _ in range(args.repeat):
            t = time.perf_counter()
            ev = Pipeline(p, ds.sample_rate).evaluate(recs)
            best = min(best, time.perf_counter() - t)
        print(f"| {threads} | {best:.3f} | "
              + " | ".join(f"{t_loop:.2f} | {t_loop / best:.1f}x" for t_loop, _ in loops.values())
              + f" | {ev.objectives['joint']:.6f} | "
              + " | ".join(f"{j:.6f}" for _, j in loops.values()) + " |")


if __name__ == "__main__":
    main()
