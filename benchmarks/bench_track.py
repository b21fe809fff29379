"""The talker tracker against issue 17's targets.

1. kemar-dev with ``configs/paper_best.toml`` and the tracker's defaults: RMSE over all
   labelled speech time, coverage (track within 10 deg), false-track share of non-speech
   time, onset to track, per recording and sigma-weighted. The defaults were chosen
   while looking at kemar-dev, so these figures are in-sample.
2. Simulated scenes the defaults never saw (``configs/simulate/table1.toml``, seed 200,
   every head turning 30-45 deg toward the talker, talkers anywhere on the full circle):
   the same metrics, and the front-back confusion share of speech time after the first
   head turn has ended.
3. The TorchScript tracker's compute per frame (1 thread): it runs once per frame hop,
   so a 10 ms chunk that completes a frame pays one step; with one speed (a random walk)
   and with the constant-velocity model's nine.
4. With ``--candidates N``: ``optimize --method track`` on kemar-dev from each ``--bases``
   config (the tracker's options, the framing and the srmr thresholds of
   ``configs/track_space.toml``), leave-one-recording-out: each recording scored with
   what the search chose on the other seven (held out), beside the in-sample choice; and
   the choice on all of kemar-dev run on the simulated scenes (held out: never searched
   on), side by side with the defaults; and the same search on other simulated scenes
   (seed 100, heads turning too), its choice run on the seed-200 scenes (held out).

    python benchmarks/bench_track.py [--dataset ../shared/data/kemar-dev] [--scenes 8] \
        [--candidates 256] [--bases configs/paper_best.toml,configs/robot_noise_whitened.toml] \
        [--space configs/track_space_gates.toml]
"""
import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchdoa.core.pipeline import Pipeline
from torchdoa.core.tracking import (
    TalkerTracker,
    recording_track,
    score_recording_track,
    weighted_track_metrics,
)
from torchdoa.functional.metrics import frontal_azimuth
from torchdoa.io.config import load_params
from torchdoa.io.dataset import load_dataset
from torchdoa.simulation.scene import SceneConfig, load_material, simulate_dataset
from torchdoa.tuning.track import TRACK_KEYS

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data" / "kemar-dev"
PAPER = ROOT / "configs" / "paper_best.toml"
TABLE1 = ROOT / "configs" / "simulate" / "table1.toml"
FRONT_BACK = ROOT / "configs" / "simulate" / "front_back.toml"
KEYS = TRACK_KEYS


def table(title, recs, per):
    print(f"\n{title}")
    print("| recording | weight | " + " | ".join(KEYS) + " |")
    print("|" + "---|" * (2 + len(KEYS)))
    for rec, m in zip(recs, per, strict=True):
        print(f"| {rec.id} | {rec.weight:g} | " + " | ".join(f"{m[k]:.3f}" for k in KEYS) + " |")
    w = weighted_track_metrics(per, [r.weight for r in recs])
    print("| sigma-weighted | | " + " | ".join(f"{w[k]:.3f}" for k in KEYS) + " |")


def run(recs, params):
    tracks = Pipeline(params).evaluate(recs).tracks
    cols = [recording_track(tr, rec, params) for rec, tr in zip(recs, tracks, strict=True)]
    per = [score_recording_track(c, tr.times, rec) for c, tr, rec in zip(cols, tracks, recs, strict=True)]
    return tracks, cols, per


def lateral_errors(recs, config, timings):
    """Per scene, the selected speech frames' error of the lateral angle (front and back
    folded: the ITD's own error), median / mean in deg, with ``config``'s selector and
    framing and each of ``timings``."""
    print(f"\nlateral-angle error of the selected speech frames, {Path(config).name}'s selector "
          "and framing, median / mean (deg)")
    print("| scene | truth (median abs) | " + " | ".join(timings) + " |")
    print("|" + "---|" * (2 + len(timings)))
    rows = {r.id: [] for r in recs}
    truth_med = {}
    for timing in timings:
        p = load_params(config).replace(timing=timing)
        for rec, tr in zip(recs, Pipeline(p).evaluate(recs).tracks, strict=True):
            speech, truth = rec.labels.frames(tr.times)
            g = tr.good & speech & torch.isfinite(tr.azimuth)
            err = torch.rad2deg((frontal_azimuth(tr.azimuth[g].double()) - frontal_azimuth(truth[g])).abs())
            rows[rec.id].append(f"{err.median():.1f} / {err.mean():.1f}" if g.any() else "-")
            truth_med[rec.id] = float(torch.rad2deg(truth[g].abs()).median()) if g.any() else float("nan")
    for rec in recs:
        print(f"| {rec.id} | {truth_med[rec.id]:.0f} | " + " | ".join(rows[rec.id]) + " |")


def whitening_diagnostic(rec, config, loadings=(0.018, 1.0)):
    """One scene's lateral-angle error of every speech frame (median, deg) with whitened
    GCC on ``config``'s framing: the causal noise estimate and, as an oracle, the mean
    spectral matrix of the label gaps, at each loading."""
    from torchdoa.core.frame_model import FrameModel
    from torchdoa.functional.framing import frame_signal
    from torchdoa.functional.head import woodworth_azimuth
    from torchdoa.functional.itd import frame_spectra, peak_lag
    from torchdoa.functional.noise import spectral_entries, whitened_gcc

    p = load_params(config).replace(timing="whitened_gcc", ear_distance_m=0.18)
    model = FrameModel.from_params(p, rec.sample_rate)
    geo = model.geometry
    frames = frame_signal(rec.audio.float(), geo.frame_length, geo.hop)
    times = (torch.arange(frames.shape[0]) * geo.hop + geo.frame_length / 2) / rec.sample_rate
    speech, truth = rec.labels.frames(times)
    spectra = frame_spectra(frames)
    _, states = model.split_state(torch.zeros(model.state_width()))
    causal, _ = model.weightings[0].estimate(frames, spectra, states[0])
    oracle = spectral_entries(spectra)[~speech].mean(0).expand_as(causal)

    def median_error(noise, loading):
        tau = peak_lag(whitened_gcc(spectra, noise, model.basis, torch.tensor(loading))) / rec.sample_rate
        az = woodworth_azimuth(tau, 0.18)
        return float(torch.rad2deg((az - frontal_azimuth(truth)).abs())[speech].median())

    print(f"\nwhitened GCC in {rec.id}, every speech frame, {p.frame_s:.2f} s: median lateral error (deg)")
    print("| noise matrix | " + " | ".join(f"loading {x:g}" for x in loadings) + " |")
    print("|---|" + "---|" * len(loadings))
    for name, noise in (("causal estimate", causal), ("label gaps (oracle)", oracle)):
        print(f"| {name} | " + " | ".join(f"{median_error(noise, x):.1f}" for x in loadings) + " |")


def searched(recs, base_path, n, sims, sim_train, space, fb_train=(), fb_weight=0.0):
    """The track search over ``space`` from one base config, leave-one-recording-out
    (``fb_train`` scenes in every fold's training, ``fb_weight`` on their front-back
    share after the turn), and its choice on all of ``recs`` run on each of ``sims``
    (``{name: recordings}``, never searched on)."""
    from dataclasses import replace

    from torchdoa.tuning.track import track_search, weighted_cost

    base = load_params(base_path)
    t0 = time.perf_counter()
    res = track_search(recs, base, space, n, [[i] for i in range(len(recs))], progress=True,
                       front_back_weight=fb_weight, extra=fb_train)
    wall = time.perf_counter() - t0
    w = [r.weight for r in recs]
    name = Path(base_path).name
    table(f"kemar-dev, optimize --method track from {name}, {n} candidates ({wall:.0f} s): HELD OUT, "
          "each recording under the choice of the fold without it", recs, res.held_out())
    print(f"track_cost held out {weighted_cost(res.held_out(), w, range(len(recs))):.3f}, "
          f"in-sample choice {weighted_cost(res.in_sample()[:len(recs)], w, range(len(recs))):.3f} "
          "(in-sample), "
          f"{name} with the default tracker {weighted_cost(res.metrics[0], w, range(len(recs))):.3f}")
    for r, c in sorted(res.chosen.items()):
        p = res.candidates[c]
        print(f"  fold without {recs[r].id}: candidate {c}, {p.frame_s:.2f} s step {p.step:.2f}, "
              f"{p.low:.2f} < r < {p.high:.2f}, walk {p.track_walk_deg_s:.1f}, "
              f"meas {p.track_meas_std_deg:.1f}, "
              f"gate {p.track_gate:.2f}, birth {p.track_birth_count} in {p.track_birth_window_s:.2f} s "
              f"within {p.track_birth_gate_deg:.0f} deg, min weight {p.track_min_weight:.2f}, "
              f"hold {p.track_hold_s:.1f} s, max speed {p.track_max_speed_deg_s:.0f} deg/s, "
              f"speed tc {p.track_speed_tc_s:.2f} s, memory {p.track_memory:.2f}, voice {p.voice}")
    best = replace(res.candidates[res.best], track=True)
    trained = f" and {len(fb_train)} front-back scenes (weight {fb_weight:g})" if fb_train else ""
    for sim_name, sim in sims.items():
        _, _, per = run(sim, best)
        table(f"{sim_name}, the choice on all of kemar-dev{trained} from {name} (held out: never "
              "searched on)", sim, per)
    if sim_train is not None:
        t0 = time.perf_counter()
        res = track_search(sim_train, base, space, n, None, progress=True)
        chosen = replace(res.candidates[res.best], track=True)
        for sim_name, sim in sims.items():
            _, _, per = run(sim, chosen)
            table(f"{sim_name}, the choice of the same search on {len(sim_train)} other table1 "
                  f"scenes (seed 100, {time.perf_counter() - t0:.0f} s; held out: never searched on)",
                  sim, per)
        print(f"  chosen on seed 100: {chosen.frame_s:.2f} s step {chosen.step:.2f}, {chosen.low:.2f} < r < "
              f"{chosen.high:.2f}, memory {chosen.track_memory:.2f}, ego suppress "
              f"{chosen.track_ego_suppress:.2f}, hold {chosen.track_hold_s:.1f} s")
    return best


def chunk_times(config, rec):
    """The scripted stream with the tracker after it (``export --track``), ``config``'s
    parameters, one recording in 10 ms chunks, 1 thread: ms per chunk."""
    from torchdoa.core.streaming import script
    from torchdoa.core.tracking import TrackingDOA

    torch.set_num_threads(1)
    p = load_params(config).replace(ear_distance_m=0.18)
    m = script(TrackingDOA(p, rec.sample_rate))
    audio = rec.audio.float()
    yaw = torch.zeros((), dtype=torch.float64)
    hop = rec.sample_rate // 100
    times = []
    for i in range(0, audio.shape[1] - hop + 1, hop):
        chunk = audio[:, i:i + hop].contiguous()
        t0 = time.perf_counter()
        m(chunk, yaw)
        times.append(time.perf_counter() - t0)
    ms = np.array(times[20:]) * 1e3
    print(f"\n{Path(config).name}, stream + tracker (TorchScript, 1 thread), {rec.id} in 10 ms chunks: "
          f"median {np.median(ms):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms, "
          f"max {ms.max():.3f} ms per chunk")


def step_times(params, frames: int = 2000):
    torch.set_num_threads(1)
    m = torch.jit.script(TalkerTracker(params))
    state = m.initial_state()
    g = torch.Generator().manual_seed(0)
    times = []
    yaw = torch.zeros((), dtype=torch.float64)
    for i in range(frames):
        az = torch.tensor(0.5 + 0.05 * float(torch.randn((), generator=g)), dtype=torch.float64)
        t0 = time.perf_counter()
        _, state = m(torch.tensor(i * 0.3, dtype=torch.float64), az, torch.tensor(0.8, dtype=torch.float64),
                     torch.tensor(i % 3 != 0), yaw, state)
        times.append(time.perf_counter() - t0)
    return np.array(times[50:]) * 1e3


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=DEFAULT)
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--candidates", type=int, default=0, help="run the track search with this many")
    ap.add_argument("--bases", default="configs/paper_best.toml,configs/robot_noise_whitened.toml")
    ap.add_argument("--space", type=Path, default=None,
                    help="the search's [track] space (default configs/track_space.toml's; "
                         "configs/track_space_gates.toml searches the selector too)")
    ap.add_argument("--front-back-weight", type=float, default=0.0,
                    help="train the search on front_back.toml scenes (seed 100) too, with this "
                         "weight on their front-back share after the turn")
    ap.add_argument("--configs", default="configs/robot_track.toml",
                    help="configs run as they are on the simulated scenes (held out)")
    ap.add_argument("--lateral", default="whitened_gcc,phat,snr_weighted_phat",
                    help="timings whose lateral-angle error the front_back scenes print, with "
                         "the last of --configs' selector and framing, and whitened GCC's in the "
                         "first scene with the label gaps' noise matrix too (empty: none)")
    args = ap.parse_args()
    from torchdoa.tuning.track import DEFAULT_SPACE, load_track_space

    space = load_track_space(args.space) if args.space else DEFAULT_SPACE
    params = load_params(PAPER)
    recs = []
    if (args.dataset / "dataset.json").is_file():
        ds = load_dataset(args.dataset)
        recs = ds.split("train")
        _, _, per = run(recs, params)
        table(f"{ds.name}, paper_best, tracker defaults (in-sample: the defaults were chosen on it)",
              recs, per)
    cfg = SceneConfig.from_toml(TABLE1)
    cfg.sections["head_turn"].update({"prob": 1.0, "count": [1, 2], "angle_deg": [30.0, 45.0],
                                      "toward_talker": 1.0})
    fb_cfg = SceneConfig.from_toml(FRONT_BACK)
    with tempfile.TemporaryDirectory() as tmp:
        made = {}
        for key, c, seed in (("table1", cfg, 200), ("front_back", fb_cfg, 300)):
            simulate_dataset(c, load_material(), args.scenes, seed, Path(tmp) / key, progress=False)
            made[key] = load_dataset(Path(tmp) / key).recordings
        sim_train = fb_train = None
        if args.candidates:
            simulate_dataset(cfg, load_material(), args.scenes, 100, Path(tmp) / "train", progress=False)
            sim_train = load_dataset(Path(tmp) / "train").recordings
        if args.candidates and args.front_back_weight:
            simulate_dataset(fb_cfg, load_material(), args.scenes, 100, Path(tmp) / "fb", progress=False)
            fb_train = load_dataset(Path(tmp) / "fb").recordings
    sims = {f"table1.toml scenes (seed 200, {args.scenes}, head turns of 30-45 deg)": made["table1"],
            f"front_back.toml scenes (seed 300, {args.scenes})": made["front_back"]}
    for name, sim in sims.items():
        _, _, per = run(sim, params)
        table(f"{name}, paper_best, tracker defaults (held out: never used for the defaults)", sim, per)
        for config in filter(None, args.configs.split(",")):
            _, _, per = run(sim, load_params(ROOT / config).replace(track=True))
            table(f"{name}, {Path(config).name} (held out: never searched on)", sim, per)
    if args.lateral and args.configs:
        last = ROOT / args.configs.split(",")[-1]
        lateral_errors(made["front_back"], last, args.lateral.split(","))
        whitening_diagnostic(made["front_back"][0], last)
    if args.candidates and recs:
        for base in args.bases.split(","):
            searched(recs, ROOT / base, args.candidates, sims, sim_train, space, fb_train or (),
                     args.front_back_weight)
    from dataclasses import replace

    chunk_times(ROOT / "configs" / "robot_track.toml", recs[0] if recs else made["table1"][0])
    for label, p in (("one speed (random walk)", params),
                     ("nine speeds (constant velocity)", replace(params, track_max_speed_deg_s=30.0))):
        ms = step_times(p)
        print(f"\nTorchScript tracker step, {label}, 1 thread: median {np.median(ms):.3f} ms, p99 "
              f"{np.percentile(ms, 99):.3f} ms, max {ms.max():.3f} ms per frame")


if __name__ == "__main__":
    main()
