"""``torchdoa simulate``: physics against independent references (the SOFA file's own
interaural phase, Kuhn's low-frequency ITD of a sphere, pyroomacoustics' Schroeder
RT60, SNRs measured from the written mixture), labels against the rendered geometry,
the dataset round trip, determinism, and the shipped example end to end."""
import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch
from scipy.signal import butter, csd, sosfiltfilt

from torchdoa.io.dataset import load_dataset
from torchdoa.simulation.hrir import read_sofa, scale_itd, spherical_head
from torchdoa.simulation.render import Geometry, Renderer
from torchdoa.simulation.room import RoomSpec
from torchdoa.simulation.scene import (
    ConfigError,
    SceneConfig,
    label_rows,
    load_material,
    material_dir,
    simulate_dataset,
    simulate_recording,
)

FS = 16000
SOFA = material_dir() / "MIT_KEMAR_normal_pinna.sofa"


def phase_slope_itd(left, right, fs, band=(200.0, 1500.0), nperseg=None):
    """ITD in samples at ``fs`` (right delay minus left) from the slope of the
    interaural cross-spectrum's phase over ``band``: scipy's Welch estimate for signals,
    one FFT for impulse responses."""
    if nperseg:
        f, p = csd(right, left, fs=fs, nperseg=nperseg)
    else:
        n = 8 * len(left)
        f = np.fft.rfftfreq(n, 1.0 / fs)
        p = np.fft.rfft(left, n) * np.conj(np.fft.rfft(right, n))
    lo, hi = np.nonzero((f >= band[0]) & (f <= band[1]))[0][[0, -1]]
    phase = np.unwrap(np.angle(p[1: hi + 1]))[lo - 1:]
    w = 2 * math.pi * f[lo: hi + 1]
    return float(phase @ w / (w @ w)) * FS


@pytest.fixture(scope="module")
def kemar():
    return read_sofa(SOFA, FS)


@pytest.fixture(scope="module")
def material():
    return load_material()


def static(pos, head, yaw=0.0):
    return Geometry(lambda t: np.repeat(np.asarray(pos)[None], len(t), 0), np.asarray(head),
                    lambda t: np.full(len(t), yaw))


def test_anechoic_talker_has_the_measured_itd_around_the_full_circle(kemar):
    import sofar

    sofa = sofar.read_sofa(str(SOFA), verify=False, verbose=False)
    fs0 = float(np.asarray(sofa.Data_SamplingRate).ravel()[0])
    rng = np.random.default_rng(0)
    x = rng.standard_normal(2 * FS)
    head = np.array([3.0, 2.5, 1.5])
    r = Renderer(kemar, None, FS, rng)
    errors = []
    for az in np.arange(-180.0, 180.0, 15.0):
        pos = head + 1.4 * np.array([math.cos(math.radians(az)), math.sin(math.radians(az)), 0.0])
        y = r.render(x, static(pos, head))
        got = phase_slope_itd(y[0], y[1], FS, nperseg=1024)
        i = int(np.argmin(np.abs(((sofa.SourcePosition[:, 0] - az) + 180) % 360 - 180)
                          + 1e3 * np.abs(sofa.SourcePosition[:, 1])))
        ref = phase_slope_itd(sofa.Data_IR[i, 0], sofa.Data_IR[i, 1], fs0)
        errors.append(got - ref)
    assert np.max(np.abs(errors)) < 0.1, np.round(errors, 3)
    # a talker on the left (channel 0) reaches the left ear first
    assert phase_slope_itd(*Renderer(kemar, None, FS, rng).render(
        x, static(head + [0, 1.4, 0], head)), FS, nperseg=1024) > 8


def test_spherical_head_has_kuhns_low_frequency_itd():
    d = 0.18
    sphere = spherical_head(d, ear_angle_deg=90.0, sample_rate=FS)
    a = d / 2
    for az in (20.0, 45.0, 70.0):
        i = sphere.nearest(az, 0.0)
        got = phase_slope_itd(sphere.ir[i, 0], sphere.ir[i, 1], FS, band=(100.0, 400.0))
        kuhn = 3 * a / 343.0 * math.sin(math.radians(sphere.azimuth_deg[i])) * FS
        assert got == pytest.approx(kuhn, rel=0.05)


def test_scaled_itd_follows_the_ear_distance(kemar):
    wider = scale_itd(kemar, 0.22)
    for az in (30.0, 60.0, -80.0):
        i = kemar.nearest(az, 0.0)
        before = phase_slope_itd(kemar.ir[i, 0], kemar.ir[i, 1], FS)
        after = phase_slope_itd(wider.ir[i, 0], wider.ir[i, 1], FS)
        assert after / before == pytest.approx(0.22 / 0.18, rel=0.04)


@pytest.mark.parametrize("rt60", [0.3, 0.6])
def test_room_response_has_the_requested_rt60(kemar, rt60):
    import pyroomacoustics.experimental as pre

    room = RoomSpec((6.3, 5.1, 3.0), rt60)
    head = np.array([2.5, 2.2, 1.5])
    r = Renderer(kemar, room, FS, np.random.default_rng(1))
    impulse = np.zeros(int(1.5 * rt60 * FS) + FS // 4)
    impulse[0] = 1.0
    brir = r.render(impulse, static(head + [1.6, 0.9, 0.2], head))
    # rt60_s is the 500 Hz - 1 kHz value: measure the 1 kHz octave band
    sos = butter(4, [707.0, 1414.0], btype="bandpass", fs=FS, output="sos")
    for ear in brir:
        got = pre.measure_rt60(sosfiltfilt(sos, ear), FS, decay_db=20)
        assert got == pytest.approx(rt60, rel=0.10)


def _speech_mask(labels, n):
    mask = np.zeros(n, dtype=bool)
    for s, e, *_ in labels.rows():
        mask[int(s * FS): int(e * FS)] = True
    return mask


def test_snr_is_as_requested(material):
    cfg = SceneConfig.from_dict({
        "dataset": {"duration_s": 20.0},
        "noise": {"room_snr_db": [18.0, 18.0], "fan_prob": 0.0, "motor_snr_db": [6.0, 6.0]},
        "conditions": [{"robot": "bursts", "head_turn": False}]})
    sim = simulate_recording(cfg, material, 0, 3)
    mix = sim.recording.audio.numpy().astype(np.float64)
    talker = sim.components["talker"]
    noise = mix - talker
    speech = _speech_mask(sim.recording.labels, mix.shape[1])
    ratio = np.mean(talker[:, speech] ** 2) / np.mean(sim.components["room"] ** 2)
    assert 10 * math.log10(ratio) == pytest.approx(18.0, abs=0.5)
    # the motors during motion, from the written activity knots
    t = np.arange(mix.shape[1]) / FS
    kt, kv = np.array(sim.motion).T
    moving = np.interp(t, kt, kv) > 0.5
    # a robot that moves has its fan on too
    motors = noise - sim.components["room"] - sim.components["fan"]
    ratio = np.mean(talker[:, speech] ** 2) / np.mean(motors[:, moving] ** 2)
    assert 10 * math.log10(ratio) == pytest.approx(6.0, abs=0.5)


def test_labels_match_the_rendered_direction_at_every_knot(material):
    cfg = SceneConfig.from_dict({
        "dataset": {"duration_s": 30.0},
        "head_turn": {"prob": 1.0, "count": [2, 3], "speed_deg_s": [40.0, 60.0]},
        "conditions": [{"talker": "mobile", "head_turn": True}]})
    for index in range(3):
        sim = simulate_recording(cfg, material, index, 11)
        rows = sim.recording.labels.rows()
        assert len(rows) >= len(sim.turns)
        for s, e, a0, a1 in rows:
            assert -180 <= a0 < 180 and -180 <= a1 < 180
            for t, a in ((s + 1e-4, a0), (e - 1e-4, a1)):
                turn = [tr for tr in sim.turns if tr[0] - 1e-6 <= t - tr[2] / 343.0 <= tr[1] + 1e-6]
                assert turn, f"label knot {t} outside every turn"
                az, _, _ = sim.talker.relative(np.array([t - turn[0][2] / 343.0]))
                err = (az[0] - a + 180) % 360 - 180
                assert abs(err) < 1.0, (index, t, az[0], a)


def test_label_rows_split_at_yaw_knots_and_the_back():
    # a talker fixed at world 170 deg; the head turns from 0 to -30 between 1 and 2 s, so
    # the relative azimuth goes 170 -> 200, crossing +-180 at 1.33 s
    def talker_az(t):
        return np.full(np.shape(t), 170.0)

    yaw = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, -30.0]])
    rows = label_rows([(0.5, 3.0, 0.0)], talker_az, yaw)
    assert [r[:2] for r in rows] == [[0.5, 1.0], [1.0, pytest.approx(1.3333, abs=1e-3)],
                                     [pytest.approx(1.3333, abs=1e-3), 2.0], [2.0, 3.0]]
    assert [r[2:] for r in rows] == [[170.0, 170.0], [170.0, 179.99], [-180.0, -160.0], [-160.0, -160.0]]


def test_dataset_round_trips_with_yaw_motion_and_back_talkers(material, tmp_path):
    cfg = SceneConfig.from_dict({
        "dataset": {"duration_s": 15.0},
        "head_turn": {"prob": 1.0, "count": [1, 1]},
        "conditions": [{"azimuth_deg": [120.0, 170.0], "head_turn": True, "robot": "throughout",
                        "weight": 3}]})
    ds = simulate_dataset(cfg, material, 2, 5, tmp_path / "sim", progress=False)
    back = load_dataset(tmp_path / "sim")
    for made, read in zip(ds.recordings, back.recordings, strict=True):
        assert read.yaw is not None
        assert np.allclose(read.yaw.time_s, made.yaw.time_s, atol=1e-4)
        assert np.allclose(read.yaw.yaw_deg, made.yaw.yaw_deg, atol=1e-4)
        assert np.allclose(read.labels.rows(), made.labels.rows(), atol=1e-2)
        assert read.weight == 3
        # behind the head: |azimuth| > 90, and world azimuth = label + yaw at every knot
        rows = np.array(read.labels.rows())
        assert np.all(np.abs(rows[:, 2]) > 90)
        with open(tmp_path / "sim" / f"{read.id}.motion.csv") as fh:
            motion = list(csv.reader(fh))
        assert motion[0] == ["time_s", "activity"] and float(motion[1][1]) == 1.0
        assert read.motion is not None and np.allclose(read.motion.at(torch.tensor([1.0, 9.0])), 1.0)
        audio, fs = sf.read(tmp_path / "sim" / f"{read.id}.flac")
        assert fs == FS and audio.shape == (15 * FS, 2)


def test_motion_bursts_keep_their_knots_in_order_up_to_the_end():
    """A burst that would start within three ramps of the end is not started: its knots
    would go back in time, and the dataset reader refuses such a REC.motion.csv. Gaps of
    0.55 s and bursts of 0.8 s over 2 s put the second burst's start at 1.625 s, inside
    the last three ramps of 0.15 s (a seed of front_back.toml hit this)."""
    from torchdoa.simulation.sources import motion_envelope

    env, knots = motion_envelope(2.0, 1000, np.random.default_rng(0), "bursts", burst_s=(0.8, 0.8),
                                 gap_s=(0.55, 0.55))
    times = [t for t, _ in knots]
    assert times == sorted(times) and len(set(times)) == len(times)
    assert times[-1] == 2.0 and len(knots) == 6  # the start, one burst's four knots, the end
    for seed in range(200):
        _, knots = motion_envelope(60.0, 100, np.random.default_rng(seed), "bursts")
        times = np.array([t for t, _ in knots])
        assert (np.diff(times) > 0).all(), seed


def test_same_seed_same_dataset(material):
    cfg = SceneConfig.from_dict({"dataset": {"duration_s": 10.0},
                                 "conditions": [{"events": "simultaneous", "robot": "bursts"}]})
    a = simulate_recording(cfg, material, 0, 7).recording
    b = simulate_recording(cfg, material, 0, 7).recording
    c = simulate_recording(cfg, material, 0, 8).recording
    assert np.array_equal(a.audio.numpy(), b.audio.numpy()) and a.labels.rows() == b.labels.rows()
    assert not np.allclose(a.audio.numpy(), c.audio.numpy())


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="unknown key 'rt60'"):
        SceneConfig.from_dict({"room": {"rt60": [0.2, 0.3]}})
    with pytest.raises(ConfigError, match="talker"):
        SceneConfig.from_dict({"conditions": [{"talker": "running"}]})
    with pytest.raises(ConfigError, match="unknown"):
        SceneConfig.from_dict({"head": {"variants": {"alien": 1.0}}})


def test_example_simulates_and_evaluates(tmp_path):
    out = tmp_path / "example"
    done = subprocess.run([sys.executable, "-m", "torchdoa", "simulate", "--example", "-o", str(out),
                           "--no-progress"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    ds = load_dataset(out)
    assert len(ds.recordings) == 3 and all(abs(r.duration_s - 30) < 1e-6 for r in ds.recordings)
    first = ds.recordings[0]
    assert first.yaw is not None and np.any(np.abs(np.array(first.labels.rows())[:, 2]) > 90)
    done = subprocess.run([sys.executable, "-m", "torchdoa", "evaluate", str(out), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    again = subprocess.run([sys.executable, "-m", "torchdoa", "simulate", "--example", "-o", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "not empty" in again.stderr


def test_hrtf_interpolation_is_exact_on_the_grid_and_between_neighbours(kemar):
    from torchdoa.simulation.hrir import HrtfTable

    table = HrtfTable(kemar, 1024)
    i = kemar.nearest(30.0, 0.0)
    ir = np.fft.irfft(table.spectra(np.array([30.0]), np.array([0.0])), 1024)[0, :, : kemar.taps]
    assert np.allclose(ir, kemar.ir[i], atol=1e-6)
    # halfway between two measured azimuths: the onsets (and so the ITD) are the mean
    a, b = kemar.nearest(30.0, 0.0), kemar.nearest(35.0, 0.0)
    mid = np.fft.irfft(table.spectra(np.array([32.5]), np.array([0.0])), 1024)[0]
    itd = [phase_slope_itd(h[0], h[1], FS) for h in (kemar.ir[a], mid, kemar.ir[b])]
    assert itd[0] < itd[1] < itd[2] and itd[1] == pytest.approx((itd[0] + itd[2]) / 2, abs=0.1)


def test_noise_clips_from_a_labelled_dataset_drive_the_motors():
    from torchdoa.io.dataset import example_path, load_dataset
    from torchdoa.simulation.sources import dataset_gaps

    ds = load_dataset(example_path())
    clips = dataset_gaps(example_path(), FS)
    total = sum(len(c) for c in clips) / FS
    speech = sum(float((r.labels.end_s - r.labels.start_s).sum()) for r in ds.recordings)
    assert clips and total < sum(r.duration_s for r in ds.recordings) - speech
    material = load_material(noise=example_path())
    cfg = SceneConfig.from_dict({"dataset": {"duration_s": 8.0},
                                 "conditions": [{"robot": "throughout", "head_turn": False}]})
    sim = simulate_recording(cfg, material, 0, 2)
    assert "noise clips" in sim.recording.notes and np.any(sim.components["motors"] != 0)


SCENE_CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "simulate"


@pytest.mark.parametrize("path", sorted(SCENE_CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_scene_distributions_load(path):
    assert SceneConfig.from_toml(path)["conditions"]


def test_front_scenes_keep_the_talker_in_front_with_the_head_still(material):
    """configs/simulate/table1_front.toml (kemar-dev's layout): Table 1's conditions, every
    label within +-80 deg and no head turn, here on its mobile condition, shortened."""
    cfg = SceneConfig.from_toml(SCENE_CONFIGS / "table1_front.toml")
    assert [(c["notes"], c["weight"]) for c in cfg["conditions"]] == [
        (c["notes"], c["weight"]) for c in SceneConfig.from_dict({})["conditions"]]
    cfg.sections["dataset"]["duration_s"] = 20.0
    for index in (1, 5):  # mobile, speech only; mobile with events
        sim = simulate_recording(cfg, material, index, 500)
        rows = sim.recording.labels.rows()
        assert rows and all(-80.0 - 1e-6 <= a <= 80.0 + 1e-6 for *_, a0, a1 in rows for a in (a0, a1))
        assert np.all(sim.talker.yaw(np.linspace(0.0, 20.0, 201)) == 0.0)
