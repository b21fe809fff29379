"""The streaming module on the robot's budget: per-chunk compute time of the TorchScript
module (1 thread, 10 ms chunks at 16 kHz, 0.34 s frames, step 0.9), beside the eager
module and the torch.export program, and the onset-to-DOA latency of the paper's
Fig. 18 for 0.35 / 0.45 / 0.6 s frames on kemar-dev, with paper_best's thresholds and
with thresholds fitted on the other recordings (leave-one-recording-out).

    python benchmarks/bench_stream.py [--dataset ../shared/data/kemar-dev] [--pt2-seconds 60]
"""
import argparse
import time
from pathlib import Path

import numpy as np
import torch

from torchdoa.config import Params, load_params
from torchdoa.dataset import load_dataset
from torchdoa.latency import LATENCY_HEADER, latency_table, stream_recording
from torchdoa.streaming import StreamingDOA, export_program, script

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "kemar-dev"
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper_best.toml"
PAPER_LATENCY_S = 0.363


def pt2_chunk_times(params: Params, audio: torch.Tensor, fs: int, chunk: int) -> np.ndarray:
    step = export_program(StreamingDOA(params, fs)).module()
    state = StreamingDOA(params, fs).initial_state()
    times = []
    for i in range(0, audio.size(1), chunk):
        x = audio[:, i:i + chunk].contiguous()
        t0 = time.perf_counter()
        _, _, *state = step(x, *state)
        times.append(time.perf_counter() - t0)
    return np.asarray(times)


def stats_ms(times: np.ndarray):
    return np.median(times) * 1e3, np.percentile(times, 99) * 1e3, times.max() * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, default=DEFAULT)
    ap.add_argument("--pt2-seconds", type=float, default=60.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the command line does
    ds = load_dataset(args.dataset)
    recs = ds.split("train")
    fs = ds.sample_rate
    params = load_params(CONFIG).replace(ear_distance_m=ds.ear_distance_m)
    audio = torch.cat([r.audio for r in recs], -1)
    chunk = fs // 100
    seconds = audio.size(1) / fs

    print(f"## per-chunk compute, {seconds:.0f} s of kemar-dev, {chunk}-sample (10 ms) chunks, "
          f"frames {params.frame_s} s step {params.step}, 1 thread\n")
    print("| module | chunks | median (ms) | p99 (ms) | max (ms) | median / 1 ms target | "
          "p99 / 5 ms target |\n|---|---|---|---|---|---|---|")
    scripted = script(StreamingDOA(params, fs))
    stream_recording(scripted, audio[:, : 10 * fs], fs)  # warm up the JIT profiler
    runs = [("TorchScript (torch.jit.script)", stream_recording(scripted, audio, fs).chunk_compute_s),
            ("eager nn.Module", stream_recording(StreamingDOA(params, fs), audio, fs).chunk_compute_s),
            (f"torch.export program ({args.pt2_seconds:g} s)",
             pt2_chunk_times(params, audio[:, : int(args.pt2_seconds * fs)], fs, chunk))]
    for name, times in runs:
        med, p99, mx = stats_ms(times)
        print(f"| {name} | {len(times)} | {med:.3f} | {p99:.3f} | {mx:.2f} | {med / 1.0:.2f} | "
              f"{p99 / 5.0:.2f} |")

    print(f"\n## onset-to-DOA latency (Fig. 18), {ds.name} split train, paper_best with "
          f"D = {params.ear_distance_m} m, 10 ms chunks, DOA within 20 deg\n")
    for held_out in (False, True):
        print("\nthresholds fitted on the other recordings (objective joint, `torchdoa "
              "latency --held-out`)\n" if held_out else "thresholds of paper_best\n")
        print(LATENCY_HEADER)
        rows = latency_table(recs, params, [0.35, 0.45, 0.6], held_out=held_out)
        for r in rows:
            print(r.markdown())
        first = rows[0]
        print(f"\n0.35 s frames: mean {first.mean_s:.3f} s vs the paper's {PAPER_LATENCY_S} s: "
              f"ratio {first.mean_s / PAPER_LATENCY_S:.2f}")
        for r in rows:
            if r.thresholds:
                print(f"{r.frame_s:.2f} s: {r.thresholds_text([rec.id for rec in recs])}")


if __name__ == "__main__":
    main()
