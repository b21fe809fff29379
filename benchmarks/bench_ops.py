"""GCC-PHAT ITD + Woodworth azimuth + SRMR ratio over 10 minutes of 16 kHz stereo.

torch batched (torchdoa.features) against a per-frame numpy/scipy loop, same run,
1 and 2 threads. Prints a markdown table.

    python benchmarks/bench_ops.py [--dataset ../shared/data/kemar-dev] [--minutes 10]
"""
import argparse
import time
from pathlib import Path

import numpy as np
import torch
from loop_reference import band_kernels, dtft_bands, frame_loop, padded_bands

from torchdoa.config import Params
from torchdoa.core.frame_model import FrameModel
from torchdoa.dataset import load_dataset
from torchdoa.framing import FrameGeometry, frame_geometry, frame_signal
from torchdoa.head import woodworth_azimuth
from torchdoa.itd import max_lag

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "kemar-dev"


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=str(DEFAULT))
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    torch.set_flush_denormal(True)  # as the command line does
    ds = load_dataset(args.dataset)
    fs = ds.sample_rate
    audio = torch.cat([r.audio for r in ds.recordings], 1)
    n = int(args.minutes * 60 * fs)
    audio = audio.repeat(1, n // audio.shape[1] + 1)[:, :n].contiguous()
    D = 0.18
    L, H = frame_geometry(0.34, 0.9, fs)
    K = max_lag(D, fs)
    model = FrameModel(FrameGeometry(fs, L, H, K, L), ["phat"], ["srmr"], Params())
    frames = frame_signal(audio, L, H)

    def batched():
        tau, rows, _ = model.features(frames)
        return woodworth_azimuth(tau[0], D), model.sequence_ratios(rows)[0]

    audio64 = audio.double().numpy()
    np_kern = band_kernels(L, fs)
    t_loop, ref = best_of(lambda: frame_loop(audio64, fs, L, H, K, D, kernels=np_kern), 1)
    dtft = dtft_bands(L, fs)
    t_dtft, ref_dtft = best_of(lambda: frame_loop(audio64, fs, L, H, K, D, kernels=dtft,
                                                  srmr="dtft"), 1)
    t_pad, ref_pad = best_of(lambda: frame_loop(audio64, fs, L, H, K, D,
                                                kernels=padded_bands(L, fs),
                                                srmr="dtft_fft"), 1)
    ratio_gap = float(np.abs(ref_dtft[:, 2] / ref[:, 2] - 1).max())
    pad_gap = float(np.abs(ref_pad[:, 2] / ref[:, 2] - 1).max())
    seconds = n / fs
    rows = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        batched()
        t_torch, (az, ratio) = best_of(batched, args.repeat)
        err = float(np.abs(az.double().numpy() - ref[:, 1]).max())
        rows.append((threads, t_torch, err))
    print(f"{seconds:.0f} s of 16 kHz stereo, frames {L} samples (0.34 s), hop {H} (step 0.9), "
          f"{frames.shape[0]} frames, GCC-PHAT ITD + Woodworth azimuth + SRMR ratio, float32\n")
    print("| threads | torch batched (s) | x real time | loop, DTFT matrix at 0.25 Hz (s) | "
          "speed-up | loop, DTFT by padded FFT (s) | speed-up | loop, closed-form SRMR (s) | "
          "speed-up | max azimuth diff (rad) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for threads, t_torch, err in rows:
        print(f"| {threads} | {t_torch:.3f} | {seconds / t_torch:.0f}x | {t_dtft:.2f} | "
              f"{t_dtft / t_torch:.1f}x | {t_pad:.2f} | {t_pad / t_torch:.1f}x | {t_loop:.2f} | "
              f"{t_loop / t_torch:.1f}x | {err:.1e} |")
    print(f"\nThe loops run numpy on one thread. SRMR ratio against the closed form, max "
          f"relative difference: DTFT matrix {ratio_gap:.1e}, DTFT by padded FFT {pad_gap:.1e}.")


if __name__ == "__main__":
    main()
