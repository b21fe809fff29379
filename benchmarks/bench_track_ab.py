"""The scripted tracker step of this checkout against another checkout's, interleaved in
one process (1 thread), with the outputs checked equal step by step.

Machines here are noisy enough that two runs minutes apart differ by more than a small
change does, so the two modules step the same measurement stream in alternation and the
ratio of their medians is the figure. The other checkout's package is copied to a
temporary folder under another name (``torchdoa_base``), so both import side by side.

    git worktree add /tmp/base <commit>
    python benchmarks/bench_track_ab.py --base /tmp/base [--config configs/robot_track_silero.toml]
"""
import argparse
import importlib
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchdoa.core.tracking import TalkerTracker
from torchdoa.io.config import load_params

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, required=True, help="a checkout of the commit to compare with")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "robot_track_silero.toml")
    ap.add_argument("--steps", type=int, default=6000)
    args = ap.parse_args()
    if not (args.base / "torchdoa" / "core" / "tracking.py").is_file():
        ap.error(f"{args.base}: not a torchdoa checkout")
    tmp = Path(tempfile.mkdtemp())
    shutil.copytree(args.base / "torchdoa", tmp / "torchdoa_base")
    sys.path.insert(0, str(tmp))
    base_tracking = importlib.import_module("torchdoa_base.core.tracking")

    torch.set_num_threads(1)
    p = load_params(args.config)
    mods = {"base": torch.jit.script(base_tracking.TalkerTracker(p)),
            "this": torch.jit.script(TalkerTracker(p))}
    states = {k: m.initial_state() for k, m in mods.items()}
    times = {k: [] for k in mods}
    g = torch.Generator().manual_seed(0)
    yaw = torch.zeros((), dtype=torch.float64)
    f64 = torch.float64
    for i in range(args.steps):
        # a talker near 29 deg, a measurement on two frames of three
        az = torch.tensor(0.5 + 0.05 * float(torch.randn((), generator=g)), dtype=f64)
        inputs = (torch.tensor(i * 0.17, dtype=f64), az, torch.tensor(0.8, dtype=f64),
                  torch.tensor(i % 3 != 0), yaw)
        outs = {}
        for k in ("base", "this") if i % 2 else ("this", "base"):
            t0 = time.perf_counter()
            outs[k], states[k] = mods[k](*inputs, states[k])
            times[k].append(time.perf_counter() - t0)
        if not torch.equal(outs["base"].nan_to_num(-1e9), outs["this"].nan_to_num(-1e9)):
            raise SystemExit(f"step {i}: the outputs differ: {outs}")
    print(f"{args.config.name}, {args.steps} steps, outputs equal at every step "
          "(TorchScript, 1 thread, interleaved)")
    print("| checkout | median (ms/step) | p99 (ms/step) |\n|---|---|---|")
    ms = {k: np.array(v[100:]) * 1e3 for k, v in times.items()}
    for k, a in ms.items():
        print(f"| {k} | {np.median(a):.3f} | {np.percentile(a, 99):.3f} |")
    print(f"| this / base | {np.median(ms['this']) / np.median(ms['base']):.2f}x | "
          f"{np.percentile(ms['this'], 99) / np.percentile(ms['base'], 99):.2f}x |")


if __name__ == "__main__":
    main()
