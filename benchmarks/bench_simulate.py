"""``torchdoa simulate`` speed and the accuracy of its block-wise rendering.

0. Physics: the ITD of an anechoic talker at 24 azimuths around the full circle against
   the SOFA file's own interaural phase (200-1500 Hz); the RT60 of generated room
   responses (Schroeder T20 by pyroomacoustics, 1 kHz octave) against the requested one.
1. Throughput: seconds of audio simulated per second of wall time, for scenes of 60 s
   with reverberation, a moving talker in every scene and head turns in every scene
   (``configs/simulate/table1.toml`` with every talker mobile and every head turning),
   on this machine; the issue's target is 100 such scenes in under 10 minutes.
2. Block updates against a finer rendering: the binaural room response is updated every
   2 degrees of relative direction or 50 ms, whichever comes first, and cross-faded by
   the overlap-add. Its error against a rendering updated 8 times as often (0.25 degree
   or 6.25 ms), for a talker walking at 40 deg/s while the head turns at 90 deg/s.

    python benchmarks/bench_simulate.py [--scenes 100] [--seconds 60]
"""
import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
from machine import fft_us_per_row

import torchdoa.simulation.render as render
from torchdoa.simulation.hrir import unit_vectors
from torchdoa.simulation.room import RoomSpec
from torchdoa.simulation.scene import SceneConfig, load_material, simulate_recording

TABLE1 = Path(__file__).resolve().parents[1] / "configs" / "simulate" / "table1.toml"


def throughput(scenes: int, seconds: float) -> None:
    cfg = SceneConfig.from_toml(TABLE1)
    cfg.sections["dataset"]["duration_s"] = seconds
    cfg.sections["head_turn"]["prob"] = 1.0
    for c in cfg["conditions"]:
        c["talker"] = "mobile"
    material = load_material()
    times = []
    for i in range(scenes):
        t0 = time.perf_counter()
        simulate_recording(cfg, material, i, 0)
        times.append(time.perf_counter() - t0)
    total = sum(times)
    audio = scenes * seconds
    print(f"\n{scenes} scenes of {seconds:g} s (every talker mobile, every head turning, "
          f"Table 1 conditions, 4 head variants)")
    print(f"{'wall s':>8} {'per scene s':>12} {'max s':>7} {'audio s / wall s':>17} "
          f"{'100 x 60 s would take':>22}")
    print(f"{total:8.1f} {total / scenes:12.2f} {max(times):7.2f} {audio / total:17.1f} "
          f"{100 * 60 / (audio / total) / 60:19.1f} min")


def phase_itd(left, right, fs, band=(200.0, 1500.0)) -> float:
    """ITD (s) from the interaural phase slope over ``band``."""
    n = 8 * max(len(left), 4096)
    f = np.fft.rfftfreq(n, 1.0 / fs)
    p = np.fft.rfft(left, n) * np.conj(np.fft.rfft(right, n))
    lo, hi = np.nonzero((f >= band[0]) & (f <= band[1]))[0][[0, -1]]
    phase = np.unwrap(np.angle(p[1: hi + 1]))[lo - 1:]
    w = 2 * math.pi * f[lo: hi + 1]
    return float(phase @ w / (w @ w))


def physics() -> None:
    import pyroomacoustics.experimental as pre
    import sofar
    from scipy.signal import butter, sosfiltfilt

    from torchdoa.simulation.scene import material_dir

    fs = 16000
    sofa = sofar.read_sofa(str(material_dir() / "MIT_KEMAR_normal_pinna.sofa"), verify=False, verbose=False)
    fs0 = float(np.asarray(sofa.Data_SamplingRate).ravel()[0])
    material = load_material()
    head = np.array([3.0, 2.5, 1.5])

    def static(pos):
        return render.Geometry(lambda t: np.repeat(pos[None], len(t), 0), head, lambda t: np.zeros(len(t)))

    r = render.Renderer(material.hrirs, None, fs, np.random.default_rng(0))
    impulse = np.zeros(fs // 2)
    impulse[0] = 1.0
    errors = []
    for az in np.arange(-180.0, 180.0, 15.0):
        pos = head + 1.4 * np.array([math.cos(math.radians(az)), math.sin(math.radians(az)), 0.0])
        y = r.render(impulse, static(pos))
        i = int(np.argmin(np.abs(((sofa.SourcePosition[:, 0] - az) + 180) % 360 - 180)
                          + 1e3 * np.abs(sofa.SourcePosition[:, 1])))
        ref = phase_itd(sofa.Data_IR[i, 0], sofa.Data_IR[i, 1], fs0)
        errors.append((phase_itd(y[0], y[1], fs) - ref) * fs)
    print(f"\nanechoic ITD at 24 azimuths vs the SOFA file's own (44.1 kHz) interaural phase: "
          f"max |error| {np.max(np.abs(errors)):.4f} samples at 16 kHz, mean {np.mean(np.abs(errors)):.4f}")
    sos = butter(4, [707.0, 1414.0], btype="bandpass", fs=fs, output="sos")
    print(f"\n{'room':>16} {'requested RT60 s':>17} {'measured left':>14} {'measured right':>15}")
    for size, rt60 in (((4.5, 3.8, 2.7), 0.25), ((6.3, 5.1, 3.0), 0.45), ((8.8, 6.9, 3.3), 0.7)):
        room = RoomSpec(size, rt60)
        h = np.array([s_ / 2 for s_ in size[:2]] + [1.5])
        rr = render.Renderer(material.hrirs, room, fs, np.random.default_rng(1))
        imp = np.zeros(int(1.5 * rt60 * fs) + fs // 4)
        imp[0] = 1.0
        geo = render.Geometry(lambda t, p=h + [1.5, 0.8, 0.2]: np.repeat(p[None], len(t), 0), h,
                              lambda t: np.zeros(len(t)))
        brir = rr.render(imp, geo)
        got = [pre.measure_rt60(sosfiltfilt(sos, e), fs, decay_db=20) for e in brir]
        print(f"{'x'.join(f'{v:g}' for v in size):>16} {rt60:17.2f} {got[0]:14.3f} {got[1]:15.3f}")


def block_error() -> None:
    material = load_material()
    fs = 16000
    room = RoomSpec((6.5, 5.2, 3.0), 0.45)
    head = np.array([3.0, 2.6, 1.5])

    def walk(t):
        az = -60.0 + 40.0 * t
        return head[None] + 1.8 * unit_vectors(az, np.full_like(az, 10.0))

    def yaw(t):
        return np.clip(90.0 * (t - 0.5), 0.0, 90.0)

    geometry = render.Geometry(walk, head, yaw)
    rng = np.random.default_rng(0)
    x = rng.standard_normal(3 * fs).astype(np.float32)
    rows = []
    for step, hop_s in ((2.0, 0.05), (0.25, 0.00625)):
        render.MAX_STEP_DEG, render.MAX_HOP_S = step, hop_s
        r = render.Renderer(material.hrirs, room, fs, np.random.default_rng(1))
        r.render(x[:fs], geometry, tail=False)  # builds the HRTF table of its FFT size
        t0 = time.perf_counter()
        y = r.render(x, geometry, tail=False)
        rows.append((step, hop_s, render.block_hop(geometry, 3.0, fs), y, time.perf_counter() - t0))
    render.MAX_STEP_DEG, render.MAX_HOP_S = 2.0, 0.05
    ref = rows[1][3]
    print("\nblock updates, early part (direct + image sources) of a talker walking at 40 deg/s "
          "while the head turns at 90 deg/s, 3 s of noise")
    print(f"{'update':>22} {'hop ms':>7} {'wall s':>7} {'error vs 8x finer dB':>21} "
          f"{'below 1.5 kHz dB':>17}")
    low = np.fft.rfftfreq(len(x), 1.0 / fs) < 1500

    def error_db(y, band=None):
        e, r = np.fft.rfft(y - ref), np.fft.rfft(ref)
        if band is not None:
            e, r = e[:, band], r[:, band]
        return 10 * math.log10(np.sum(np.abs(e) ** 2) / np.sum(np.abs(r) ** 2) + 1e-30)

    for step, hop_s, hop, y, wall in rows:
        label = f"{step:g} deg / {hop_s * 1e3:g} ms"
        same = y is ref
        print(f"{label:>22} {hop / fs * 1e3:7.2f} {wall:7.2f} "
              f"{'(reference)' if same else f'{error_db(y):.1f}':>21} "
              f"{'' if same else f'{error_db(y, low):.1f}':>17}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    print(f"machine: {1e6 / fft_us_per_row(64):,.0f} real FFTs of 10880 points per second (1 thread); "
          f"torch threads {torch.get_num_threads()}")
    physics()
    block_error()
    if args.scenes > 0:
        throughput(args.scenes, args.seconds)


if __name__ == "__main__":
    main()
