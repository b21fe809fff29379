"""The tracked stream's compute per 10 ms chunk with a frame's work in one chunk and
spread over two or three (``stream_stages``), side by side in one run.

A chunk that completes a frame pays the frame's timing, its selection and the tracker
at once, which sets the p99 (issue 17's budget: median <= 1 ms, p99 <= 5 ms per 10 ms
chunk, TorchScript, 1 thread). ``stream_stages = 2`` runs the selection one chunk later
and ``3`` the tracker one more: the same rows, each stage one chunk later. The modules
run in alternation on the same chunks (so the machine's moods fall on all of them
alike), and their outputs are checked equal at every chunk. The 10880-point rfft's rate
is printed before and after, to name the machine's speed.

    python benchmarks/bench_stages.py [--dataset ../shared/data/kemar-dev] \\
        [--configs configs/robot_track.toml,configs/robot_noise.toml] [--recordings r01,r05] \\
        [--seconds 120] [--plot stages.png]

``--plot`` draws each configuration's compute per chunk against the share of chunks
slower than it (log-log), one line per stage count, with the 1 ms and 5 ms budget lines:
where a line crosses 1 % is its p99.
"""
import argparse
import time
from pathlib import Path

import numpy as np
import torch
from machine import fft_us_per_row

from torchdoa.core.streaming import script
from torchdoa.core.tracking import TrackingDOA
from torchdoa.io.config import load_params
from torchdoa.io.dataset import example_path, load_dataset

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data" / "kemar-dev"
STAGES = (1, 2, 3)


def chunk_times(params, rec, seconds: float) -> dict:
    """Milliseconds per 10 ms chunk of each stage count's scripted tracked stream, the
    modules called in turn on every chunk; their outputs must be equal."""
    modules = {s: script(TrackingDOA(params.replace(stream_stages=s), rec.sample_rate)) for s in STAGES}
    audio = rec.audio.float()[:, : int(seconds * rec.sample_rate)]
    yaw = torch.zeros((), dtype=torch.float64)
    hop = rec.sample_rate // 100
    times = {s: [] for s in STAGES}
    out = {s: [] for s in STAGES}
    for i in range(0, audio.shape[1] - hop + 1, hop):
        chunk = audio[:, i:i + hop].contiguous()
        for s, m in modules.items():
            t0 = time.perf_counter()
            rows, track = m(chunk, yaw)
            times[s].append(time.perf_counter() - t0)
            out[s].append(track)
    for s, m in modules.items():
        out[s].append(m.flush()[1])
        assert torch.equal(torch.cat(out[s]).nan_to_num(-99.0), torch.cat(out[1]).nan_to_num(-99.0)), s
    return {s: np.array(t[20:]) * 1e3 for s, t in times.items()}


def plot_tails(measured: dict, path: Path) -> Path:
    """One panel per configuration: ms per chunk (x) against the share of chunks at
    least that slow (y), a line per stage count and recording."""
    from torchdoa.io.plots import _pyplot, _save

    plt = _pyplot()
    configs = sorted({c for c, _ in measured})
    fig, axes = plt.subplots(1, len(configs), figsize=(4.2 * len(configs), 3.6), squeeze=False,
                             sharey=True)
    styles = {1: "-", 2: "--", 3: ":"}
    for ax, config in zip(axes[0], configs, strict=True):
        for (c, rec_id), ms in measured.items():
            if c != config:
                continue
            for s, t in ms.items():
                x = np.sort(t)
                share = 1.0 - np.arange(x.size) / x.size
                ax.loglog(x, share, styles[s], label=f"{rec_id}, {s} stage{'s' if s > 1 else ''}")
        for budget in (1.0, 5.0):
            ax.axvline(budget, color="grey", lw=0.8)
        ax.axhline(0.01, color="grey", lw=0.8, ls="--")
        ax.set_title(config)
        ax.set_xlabel("compute per 10 ms chunk (ms)")
    axes[0][0].set_ylabel("share of chunks at least that slow")
    axes[0][-1].legend(fontsize=7)
    return _save(fig, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=DEFAULT)
    ap.add_argument("--configs", default="configs/robot_track.toml,configs/robot_noise.toml")
    ap.add_argument("--recordings", default="r01,r05", help="ids (default: kemar-dev's r01 and r05)")
    ap.add_argument("--seconds", type=float, default=120.0, help="of each recording")
    ap.add_argument("--plot", type=Path, help="PNG of the chunk times' tails")
    args = ap.parse_args()
    torch.set_num_threads(1)
    dataset = args.dataset if (args.dataset / "dataset.json").is_file() else example_path()
    recs = load_dataset(dataset).recordings
    wanted = [r for r in recs if r.id in args.recordings.split(",")] or recs[:2]
    print(f"10880-point rfft, 1 thread: {fft_us_per_row(2):.1f} us per row in a 2-row call, "
          f"{fft_us_per_row(64):.1f} in a batch of 64")
    print(f"\n{dataset.name}, {args.seconds:g} s of each recording in 10 ms chunks, TorchScript, 1 thread")
    print("| config | recording | stages | median (ms/chunk) | p99 (ms/chunk) | max (ms) "
          "| p99 / one stage's | delay of a track row |")
    print("|---|---|---|---|---|---|---|---|")
    measured = {}
    for config in args.configs.split(","):
        params = load_params(ROOT / config).replace(ear_distance_m=0.18)
        for rec in wanted:
            ms = chunk_times(params, rec, args.seconds)
            measured[(Path(config).name, rec.id)] = ms
            p99_one = np.percentile(ms[1], 99)
            for s in STAGES:
                p99 = np.percentile(ms[s], 99)
                print(f"| {Path(config).name} | {rec.id} | {s} | {np.median(ms[s]):.3f} | {p99:.2f} | "
                      f"{ms[s].max():.2f} | {p99 / p99_one:.2f}x | +{10 * (s - 1)} ms |")
    if args.plot:
        print(f"\nwrote {plot_tails(measured, args.plot)}")
    print(f"\n10880-point rfft, 1 thread, after: {fft_us_per_row(2):.1f} us per row in a 2-row call, "
          f"{fft_us_per_row(64):.1f} in a batch of 64")


if __name__ == "__main__":
    main()
