import math

import numpy as np
import pytest
import scipy.signal as ss
import torch
from conftest import CONFIGS

from torchdoa.config import Params
from torchdoa.dataset import Labels, Recording, read_labels
from torchdoa.functional.metrics import paired_turn_bootstrap, recording_bootstrap, speech_turns
from torchdoa.metrics import frame_counts, label_frames, scores, weighted_objectives
from torchdoa.pipeline import Pipeline, objectives_of, score_track


def test_label_frames_hand_made(tmp_path):
    path = tmp_path / "l.csv"
    path.write_text("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n"
                    "1.0,2.0,10,30\n3.0,4.0,-40,-40\n")
    lab = read_labels(path)
    times = torch.tensor([0.5, 1.0, 1.5, 2.0, 2.5, 3.25, 3.999, 4.0])
    speech, az = label_frames(times, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                              lab.azimuth_end_deg)
    assert speech.tolist() == [False, True, True, False, False, True, True, False]
    np.testing.assert_allclose(np.rad2deg(az.numpy())[speech.numpy()],
                               [10, 20, -40, -40], atol=1e-9)


def test_scores_hand_made():
    good = torch.tensor([1, 1, 0, 1, 0, 0], dtype=torch.bool)
    speech = torch.tensor([1, 0, 1, 1, 1, 0], dtype=torch.bool)
    err = torch.tensor([0.1, 9.0, 9.0, -0.3, 9.0, 9.0], dtype=torch.float64)
    c = frame_counts(good, speech, err)
    s = scores(c["n_good"], c["n_speech"], c["tp"], c["sse"])
    # tp = 2, good = 3, speech = 4
    assert float(s["precision"]) == pytest.approx(2 / 3)
    assert float(s["recall"]) == pytest.approx(2 / 4)
    assert float(s["f1"]) == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert float(s["mse"]) == pytest.approx((0.01 + 0.09) / 2)
    none = scores(torch.tensor(0), torch.tensor(4), torch.tensor(0), torch.tensor(0.0))
    assert float(none["f1"]) == 0 and math.isinf(float(none["mse"])) and bool(none["failed"])


def test_objectives_hand_made():
    f1 = torch.tensor([0.5, 0.8, 0.6], dtype=torch.float64)
    mse = torch.tensor([0.1, 0.2, 0.05], dtype=torch.float64)
    w = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    ok = torch.zeros(3, dtype=torch.bool)
    o = weighted_objectives(f1, mse, ok, w, 0.34, 0.5)
    assert float(o["classification"]) == pytest.approx(-(0.5 + 1.6 + 1.8) / 6)
    assert float(o["doa"]) == pytest.approx((0.1 + 0.4 + 0.15) / 6)
    joint = (0.1 / 0.5 + 2 * 0.2 / 0.8 + 3 * 0.05 / 0.6) / 6
    assert float(o["joint"]) == pytest.approx(joint)
    assert float(o["joint_reg"]) == pytest.approx(joint + 0.17)
    fail = torch.tensor([False, True, False])
    o = weighted_objectives(f1, mse, fail, w, 0.34)
    assert all(math.isinf(float(v)) and float(v) > 0 for v in o.values())


def numpy_track(audio: np.ndarray, fs: int, p: Params):
    """Independent per-frame pipeline in numpy/scipy, written from METHOD.md."""
    L = round(p.frame_s * fs)
    H = max(1, round(p.step * L))
    tau_max = p.ear_distance_m * (np.pi / 2 + 1) / (2 * p.c)
    K = int(np.floor(tau_max * fs))
    from scipy.optimize import brentq
    bands = [(4 * 32 ** (k / 7) * (np.sqrt(1 + 1 / 16) - 0.25),
              4 * 32 ** (k / 7) * (np.sqrt(1 + 1 / 16) + 0.25)) for k in range(8)]
    out = []
    for start in range(0, audio.shape[1] - L + 1, H):
        fr = audio[:, start:start + L].astype(np.float64)
        x, y = np.fft.rfft(fr[0], 2 * L), np.fft.rfft(fr[1], 2 * L)
        g = x * np.conj(y)
        r = np.fft.irfft(g / (np.abs(g) + 1e-12), 2 * L)
        c = np.array([r[(-j) % (2 * L)] for j in range(-K, K + 1)])
        i = int(np.argmax(c))
        lag = i - K
        if 0 < i < 2 * K:
            d = c[i - 1] - 2 * c[i] + c[i + 1]
            if d < 0:
                lag += 0.5 * (c[i - 1] - c[i + 1]) / d
        tau = lag / fs
        u = np.clip(2 * p.c * tau / p.ear_distance_m, -(np.pi / 2 + 1), np.pi / 2 + 1)
        theta = brentq(lambda t, u=u: t + np.sin(t) - u, -np.pi / 2, np.pi / 2)
        env = np.abs(ss.hilbert(fr.mean(0)))
        e = env - env.mean()
        ac = np.correlate(e, e, "full")[L - 1:]
        k = np.arange(1, L)
        energies = []
        for lo, hi in bands:
            w = np.concatenate([[hi - lo], fs / (np.pi * k) * (np.sin(2 * np.pi * hi * k / fs)
                                                               - np.sin(2 * np.pi * lo * k / fs))])
            energies.append(ac @ w)
        ratio = sum(energies[:4]) / sum(energies[4:])
        out.append(((start + L / 2) / fs, tau, theta, ratio, p.low < ratio < p.high))
    return np.array(out)


def test_pipeline_against_numpy_per_frame(kemar):
    rec = kemar.recordings[2]
    n = 12 * rec.sample_rate
    sub = Recording(rec.id, rec.audio[:, :n].double(), rec.sample_rate,
                    Labels.from_rows([r for r in rec.labels.rows() if r[1] < 12]), rec.split,
                    rec.weight)
    p = Params(ear_distance_m=0.184)
    track = Pipeline(p, rec.sample_rate, torch.float64).estimate(sub.audio)
    ref = numpy_track(sub.audio.numpy(), rec.sample_rate, p)
    np.testing.assert_allclose(track.times.numpy(), ref[:, 0])
    np.testing.assert_allclose(track.itd.numpy(), ref[:, 1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(track.azimuth.numpy(), ref[:, 2], atol=1e-9)
    np.testing.assert_allclose(track.ratio.numpy(), ref[:, 3], rtol=1e-8)
    assert track.good.tolist() == ref[:, 4].astype(bool).tolist()
    # metrics of the same frames, computed independently
    res = score_track(track, sub)
    lab = np.array(sub.labels.rows())
    speech = np.zeros(len(ref), bool)
    truth = np.zeros(len(ref))
    for i, t in enumerate(ref[:, 0]):
        for s, e, a0, a1 in lab:
            if s <= t < e:
                speech[i] = True
                truth[i] = np.deg2rad(a0 + (t - s) / (e - s) * (a1 - a0))
    good = ref[:, 4].astype(bool)
    hit = good & speech
    assert res.n_speech == speech.sum() and res.n_good == good.sum()
    mse = np.mean((ref[hit, 2] - truth[hit]) ** 2)
    assert res.mse == pytest.approx(mse, rel=1e-6)
    assert res.f1 == pytest.approx(2 * hit.sum() / (good.sum() + speech.sum()))


def test_kemar_end_to_end_with_calibrated_d(kemar):
    from torchdoa.config import load_params
    from torchdoa.pipeline import calibrate_ear_distance

    train = kemar.split("train")
    cal = calibrate_ear_distance(train, load_params(CONFIGS / "paper_best.toml"), n_boot=50)
    assert 0.15 < cal.ear_distance_m < 0.22 and 0 < cal.std_m < 0.01
    p = load_params(CONFIGS / "paper_best.toml").replace(ear_distance_m=cal.ear_distance_m)
    ev = Pipeline(p, kemar.sample_rate).evaluate(train)
    assert len(ev.recordings) == 8
    assert all(not r.failed for r in ev.recordings)
    again = objectives_of(ev.recordings, p.frame_s)
    assert again == ev.objectives
    assert -1 < ev.objectives["classification"] < -0.5  # F1 well above chance
    assert 0 < ev.objectives["doa"] < 0.5


def test_front_back_confusion_and_mirror_error():
    """A frontal estimate of a talker behind the head is scored against the truth's
    mirror and counted as a confusion; near the interaural axis (75-105 deg) it is not."""
    from torchdoa.core.pipeline import Track

    # truth: 135 (behind left), 30 (front), 90 (on the axis), -150 (behind right)
    rows = [[0.0, 1.0, 135.0, 135.0], [1.0, 2.0, 30.0, 30.0], [2.0, 3.0, 90.0, 90.0],
            [3.0, 4.0, -150.0, -150.0]]
    rec = Recording("r", torch.zeros(2, 64000), 16000, Labels.from_rows(rows))
    est_deg = [44.0, 30.0, 80.0, -31.0]  # mirrors: 45, 150, 90, -30
    track = Track(torch.tensor([0.5, 1.5, 2.5, 3.5], dtype=torch.float64),
                  torch.zeros(4), torch.deg2rad(torch.tensor(est_deg, dtype=torch.float64)),
                  torch.ones(4), torch.ones(4, dtype=torch.bool))
    res = score_track(track, rec)
    assert res.n_confused == 2  # the two back talkers; 90 deg lies in the band
    errors_deg = np.array([44 - 45, 30 - 30, 80 - 90, -31 - (-30)])
    assert res.mse == pytest.approx(np.mean(np.deg2rad(errors_deg) ** 2), rel=1e-12)
    assert res.mae_deg == pytest.approx(np.mean(np.abs(errors_deg)), rel=1e-12)
    # a frontal talker estimated at its mirror's side is a confusion too
    rec2 = Recording("r", torch.zeros(2, 16000), 16000, Labels.from_rows([[0, 1, 20.0, 20.0]]))
    back = Track(torch.tensor([0.5], dtype=torch.float64), torch.zeros(1),
                 torch.deg2rad(torch.tensor([155.0], dtype=torch.float64)), torch.ones(1),
                 torch.ones(1, dtype=torch.bool))
    assert score_track(back, rec2).n_confused == 1


def test_speech_turns_join_touching_rows():
    # rows [1, 3) and [3, 4) touch: one turn (a walker labelled in two rows); [6, 8) another
    start, end = torch.tensor([1.0, 3.0, 6.0]), torch.tensor([3.0, 4.0, 8.0])
    times = torch.tensor([0.5, 1.0, 2.9, 3.0, 3.9, 4.0, 5.0, 6.5, 8.0])
    assert speech_turns(times, start, end).tolist() == [-1, 0, 0, 0, 0, -1, -1, 1, -1]
    assert speech_turns(times, start[:0], end[:0]).tolist() == [-1] * 9


def test_paired_turn_bootstrap_against_a_numpy_loop():
    rng = np.random.default_rng(3)
    turns = 12
    # each turn has its own offset: frames within a turn are correlated
    offset = rng.gamma(2.0, 2.0, turns)
    turn_a, turn_b = rng.integers(0, turns, 300), rng.integers(0, turns, 200)
    err_a = offset[turn_a] + rng.exponential(1.0, 300)
    err_b = offset[turn_b] + rng.exponential(1.5, 200)
    diff, low, high = paired_turn_bootstrap(torch.from_numpy(err_a), torch.from_numpy(turn_a),
                                            torch.from_numpy(err_b), torch.from_numpy(turn_b),
                                            draws=4000, seed=1)
    assert diff == pytest.approx(err_a.mean() - err_b.mean(), rel=1e-12)
    # the same resampling written out: turns drawn with replacement, both methods' frames
    ref = []
    for _ in range(4000):
        pick = rng.integers(0, turns, turns)
        ia = np.concatenate([np.flatnonzero(turn_a == k) for k in pick])
        ib = np.concatenate([np.flatnonzero(turn_b == k) for k in pick])
        if ia.size and ib.size:
            ref.append(err_a[ia].mean() - err_b[ib].mean())
    ref_low, ref_high = np.quantile(ref, [0.025, 0.975])
    width = ref_high - ref_low
    assert abs(low - ref_low) < 0.15 * width and abs(high - ref_high) < 0.15 * width
    # pairing: the turns' shared offsets cancel, so the interval is far narrower than
    # the two means' own spreads
    own = [err_a[np.concatenate([np.flatnonzero(turn_a == k) for k in rng.integers(0, turns, turns)])].mean()
           for _ in range(2000)]
    assert high - low < 0.5 * (np.quantile(own, 0.975) - np.quantile(own, 0.025))


def test_paired_turn_bootstrap_shift_and_edges():
    err = torch.rand(50, dtype=torch.float64)
    turn = torch.arange(50) % 7
    # the same frames 0.5 worse: every draw's difference is exactly -0.5
    diff, low, high = paired_turn_bootstrap(err, turn, err + 0.5, turn)
    assert (diff, low, high) == pytest.approx((-0.5, -0.5, -0.5), abs=1e-12)
    assert all(math.isnan(x) for x in paired_turn_bootstrap(err[:0], turn[:0], err, turn))
    with pytest.raises(ValueError, match="speech frames"):
        paired_turn_bootstrap(err, turn - 1, err, turn)
    with pytest.raises(ValueError, match="level"):
        paired_turn_bootstrap(err, turn, err, turn, level=1.0)


def test_recording_bootstrap_against_a_numpy_loop():
    """The weighted mean over the recordings where the figure is finite, as
    ``weighted_track_metrics`` takes it, and its percentile interval against the same
    resampling written out in numpy with its own generator (within 15 % of the width);
    paired with a baseline, a figure 0.5 above it everywhere gives exactly 0.5 at zero
    width, and the pairing makes a shared per-recording part cancel."""
    from torchdoa.core.tracking import weighted_track_metrics

    rng = np.random.default_rng(5)
    n = 40
    # a few recordings carry most of it, as the head-turn scenes' front-back does
    v = np.where(rng.random(n) < 0.15, rng.uniform(0.2, 0.9, n), rng.uniform(0.0, 0.02, n))
    v[[3, 17]] = np.nan
    w = rng.choice([1.0, 2.0, 3.0], n)
    est, low, high = recording_bootstrap(torch.from_numpy(v), torch.from_numpy(w), draws=4000, seed=2)
    want = weighted_track_metrics([{"x": float(x)} for x in v], list(w))["x"]
    assert est == pytest.approx(want, rel=1e-12)
    ref = []
    for _ in range(4000):
        pick = rng.integers(0, n, n)
        x, ww = v[pick], w[pick]
        ok = np.isfinite(x)
        ref.append((x[ok] * ww[ok]).sum() / ww[ok].sum())
    ref_low, ref_high = np.quantile(ref, [0.025, 0.975])
    width = ref_high - ref_low
    assert low < est < high
    assert abs(low - ref_low) < 0.15 * width and abs(high - ref_high) < 0.15 * width
    shared = rng.uniform(0.0, 1.0, n)
    a, b = torch.from_numpy(shared + 0.5), torch.from_numpy(shared)
    diff, dlow, dhigh = recording_bootstrap(a, torch.from_numpy(w), baseline=b)
    assert diff == pytest.approx(0.5, abs=1e-12)
    assert dlow == pytest.approx(0.5, abs=1e-12) and dhigh == pytest.approx(0.5, abs=1e-12)
    _, olow, ohigh = recording_bootstrap(a, torch.from_numpy(w))
    assert ohigh - olow > 0.1
    nan = torch.full((4,), float("nan"), dtype=torch.float64)
    assert all(math.isnan(x) for x in recording_bootstrap(nan, torch.ones(4)))
    with pytest.raises(ValueError, match="weights"):
        recording_bootstrap(torch.ones(3), -torch.ones(3))
    with pytest.raises(ValueError, match="one figure"):
        recording_bootstrap(torch.ones(3), torch.ones(4))
