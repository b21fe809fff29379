"""The noise-aware weightings (torchdoa/functional/noise.py): the causal noise
estimate against a numpy loop, synthetic scenes of a talker beside a louder coherent
noise source, stream rows equal to estimate's, and gradients."""
import math

import numpy as np
import pytest
import torch
from conftest import assert_stream_rows_equal_estimate, fan_scene

from torchdoa.core.pipeline import Pipeline
from torchdoa.functional.itd import frame_spectra, lag_basis
from torchdoa.functional.noise import (
    decayed_sums,
    noise_frames,
    noise_state_width,
    noise_subtracted_phat,
    snr_weighted_phat,
    track_noise,
    whitened_gcc,
)
from torchdoa.io.config import Params

FS = 16000
TALKER, NOISE = 3.4, -6.0  # delays in samples
AWARE = ("noise_subtracted_phat", "snr_weighted_phat", "whitened_gcc")


def scene(snr_db: float, seed: int = 0, quiet_s: float = 1.0, talk_s: float = 1.5):
    """The fan at ``NOISE`` samples and the talker at ``TALKER`` (conftest's ``fan_scene``)."""
    return fan_scene(snr_db, TALKER, NOISE, seed, quiet_s, talk_s)


def talk_lags(timing: str, audio: torch.Tensor, **options) -> np.ndarray:
    """The ITDs in samples of the frames wholly inside the talk (after 1 s)."""
    params = Params(timing=timing, frame_s=0.2, step=0.5, **options)
    track = Pipeline(params, FS, torch.float64).estimate(audio)
    inside = track.times.numpy() - 0.1 >= 1.0
    return track.itd.numpy()[inside] * FS


@pytest.mark.parametrize("snr_db", [0.0, -5.0])
def test_plain_phat_locks_onto_the_louder_noise(snr_db):
    lags = talk_lags("phat", scene(snr_db))
    assert np.all(np.abs(lags - NOISE) < 0.5)


@pytest.mark.parametrize("snr_db", [0.0, -5.0])
@pytest.mark.parametrize("timing", ["noise_subtracted_phat", "whitened_gcc"])
def test_noise_aware_weightings_find_the_talker(timing, snr_db):
    lags = talk_lags(timing, scene(snr_db))
    assert len(lags) >= 10
    assert np.all(np.abs(lags - TALKER) < 0.5), lags


def test_snr_weighted_phat_finds_the_talker_at_0_db():
    # At -5 dB its gains do not hold: see the module docstring and benchmarks/README.md.
    lags = talk_lags("snr_weighted_phat", scene(0.0))
    assert np.all(np.abs(lags - TALKER) < 0.5), lags


def test_noise_frames_follow_the_window_minimum():
    power = torch.tensor([1.0, 1.2, 5.0, 1.1, 4.0, 0.5, 0.7])
    history = torch.zeros(2)  # a new stream: no frames before
    noise, carried = noise_frames(power, history, 1.5, 3)
    # Window of 3 frames (itself and 2 before): min 1, 1, 1, 1.1, 1.1, 0.5, 0.5.
    assert noise.tolist() == [1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 1.0]
    torch.testing.assert_close(carried[-1], 1.0 / (power[-2:] + 1e-20))


def test_decayed_sums_equal_a_loop():
    g = torch.Generator().manual_seed(1)
    values = torch.randn(3, 9, 5, generator=g, dtype=torch.float64)
    weights = (torch.rand(3, 9, generator=g) > 0.4).double()
    state = torch.randn(3, 5, generator=g, dtype=torch.float64)
    decay = torch.tensor(0.8, dtype=torch.float64)
    got = decayed_sums(values, weights, decay, state)
    s = state.clone()
    for t in range(9):
        c = (1 - (1 - decay) * weights[:, t]).unsqueeze(-1)
        s = c * s + (1 - c) * values[:, t]
        torch.testing.assert_close(got[:, t], s, rtol=1e-12, atol=1e-12)


def test_noise_estimate_is_the_mean_of_the_noise_frames_before():
    """With decay -> 1 the estimate is the plain mean of the noise frames' spectral
    matrices before each frame (numpy), and blocks continue from the carried state."""
    audio = scene(0.0)
    frames = audio.unfold(-1, 3200, 1600).transpose(0, 1).contiguous()  # (frames, 2, L)
    spectra = frame_spectra(frames)
    bins = spectra.size(-1)
    state = torch.zeros(noise_state_width(bins, 20), dtype=torch.float64)
    decay = torch.tensor(1.0 - 1e-9, dtype=torch.float64)
    est, carried = track_noise(frames, spectra, state, decay, 1.5, bins, 20)
    x = np.fft.rfft(frames.numpy(), 6400)
    power = (frames.numpy() ** 2).mean((-1, -2))
    kept = []
    for t in range(frames.size(0)):
        if kept:
            m = np.mean([x[s, 0] * np.conj(x[s, 1]) for s in kept], 0)
            np.testing.assert_allclose(est[t, 2 * bins:3 * bins].numpy(), m.real, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(est[t, 3 * bins:].numpy(), m.imag, rtol=1e-6, atol=1e-6)
        else:
            assert est[t].abs().max() == 0
        if power[t] <= 1.5 * power[max(0, t - 19):t + 1].min():
            kept.append(t)
    assert 8 <= len(kept) < frames.size(0)  # the quiet second and the talk's dips
    est2, _ = track_noise(frames[7:], spectra[7:], carried[6], decay, 1.5, bins, 20)
    torch.testing.assert_close(est2, est[7:], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("snr_db", [0.0, 18.0])
@pytest.mark.parametrize("talker_lag", [1, 3, 6])
def test_whitened_gcc_finds_a_talker_beside_a_coherent_noise(talker_lag, snr_db):
    """Free field: a coherent noise at lag 0 (a fan on the interaural axis's normal) and
    a white talker ``talker_lag`` samples away, louder by ``snr_db``; the noise matrix
    from noise-only frames. The whitened peak stays at the talker's analytic delay, even
    one sample from the noise (benchmarks/README.md: in a room, a talker within a sample
    of the fan is lost with it)."""
    from torchdoa.functional.itd import peak_lag
    from torchdoa.functional.noise import spectral_entries

    g = torch.Generator().manual_seed(talker_lag)
    n = 2048

    def frame(talker_db):
        fan = torch.randn(n, generator=g, dtype=torch.float64)
        s = torch.randn(n + talker_lag, generator=g, dtype=torch.float64) * 10 ** (talker_db / 20)
        # left leads by talker_lag samples: tau > 0
        return torch.stack([fan + s[talker_lag:], fan + s[:n]])

    noise = spectral_entries(frame_spectra(torch.stack([frame(-300.0) for _ in range(30)]))).mean(0)
    spectra = frame_spectra(frame(snr_db))
    corr = whitened_gcc(spectra, noise, lag_basis(2 * n, 10, torch.float64),
                        torch.tensor(Params().whiten_loading, dtype=torch.float64))
    assert abs(float(peak_lag(corr)) - talker_lag) < 0.5


def test_whitened_gcc_with_white_noise_is_gcc_over_the_noise_power():
    """N = s^2 I: the lag-dependent part is Re(G exp(-i w j)) / s^2 (loading -> 0)."""
    g = torch.Generator().manual_seed(2)
    frames = torch.randn(4, 2, 64, generator=g, dtype=torch.float64)
    spectra = frame_spectra(frames)
    bins = spectra.size(-1)
    s2 = torch.rand(bins, generator=g, dtype=torch.float64) + 0.5
    noise = torch.cat([s2, s2, torch.zeros(2 * bins, dtype=torch.float64)]).expand(4, -1)
    basis = lag_basis(128, 5, torch.float64)
    got = whitened_gcc(spectra, noise, basis, torch.tensor(1e-12, dtype=torch.float64))
    x = np.fft.rfft(frames.numpy(), 128)
    p = (np.abs(x) ** 2).sum(1)
    w = np.full(bins, 2.0)
    w[[0, -1]] = 1.0
    lags = np.arange(-5, 6)
    ph = np.exp(-2j * np.pi * np.arange(bins)[:, None] * lags[None, :] / 128)
    ref = ((w / 128) * (p / (2 * s2.numpy())))[:, :, None] \
        + ((w / 128) * (x[:, 0] * np.conj(x[:, 1]) / s2.numpy()))[:, :, None] * ph
    ref = ref.real.sum(1)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-6)


@pytest.mark.parametrize("timing", AWARE)
def test_stream_rows_equal_estimate(timing, kemar):
    rec = kemar.recordings[4]  # r05: robot motion noise
    params = Params(timing=timing, frame_s=0.2, step=0.5, ear_distance_m=kemar.ear_distance_m)
    # G - N cancels where a bin holds noise alone: float32 rounding of the noise sums
    # (a block's matrix product against frame-by-frame) grows there to ~1e-5 of the
    # peak ratio, so the subtraction is held to 1e-4.
    rtol = 1e-4 if timing == "noise_subtracted_phat" else 1e-5
    assert_stream_rows_equal_estimate(params, rec.audio[:, :8 * FS].float(), FS, rtol)


def test_gradients_reach_the_parameters():
    g = torch.Generator().manual_seed(3)
    frames = torch.randn(5, 2, 24, generator=g, dtype=torch.float64)
    spectra = frame_spectra(frames)
    bins = spectra.size(-1)
    basis = lag_basis(48, 3, torch.float64)
    state = torch.rand(noise_state_width(bins, 3), generator=g, dtype=torch.float64)
    state[4 * bins] = 2.0  # a count of earlier noise frames
    state[4 * bins + 1:] = 0.0

    def noise(decay):
        return track_noise(frames, spectra, state, decay, 10.0, bins, 3)[0]

    decay = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    floor = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    beta = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    loading = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    x = spectra.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: noise_subtracted_phat(spectra, noise(d), basis),
                                    (decay,))
    assert torch.autograd.gradcheck(
        lambda d, b: snr_weighted_phat(spectra, noise(d), basis, torch.tensor(0.0,
                                       dtype=torch.float64), b), (decay, beta))
    assert torch.autograd.gradcheck(
        lambda f: snr_weighted_phat(spectra, noise(decay.detach()), basis, f,
                                    torch.tensor(3.0, dtype=torch.float64)), (floor,))
    assert torch.autograd.gradcheck(lambda d, lo, s: whitened_gcc(s, noise(d), basis, lo),
                                    (decay, loading, x))
    assert math.isfinite(float(decay.detach()))


def test_grid_equals_the_pipeline_at_every_step():
    """The noise estimate's time constants are in seconds: the lattice runs each step
    with its own hop (a model built for one hop would give other steps wrong ITDs)."""
    from conftest import assert_grid_equals_pipeline

    from torchdoa.io.config import SearchSpace
    from torchdoa.io.dataset import example_path, load_dataset

    ds = load_dataset(example_path())
    space = SearchSpace(voice=("po",), timing=("whitened_gcc", "noise_subtracted_phat"),
                        frame_s=(0.3, 0.3, 0.1), step=(0.5, 1.0, 0.5), low=(1.0, 2.0, 0.5),
                        high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=ds.ear_distance_m, noise_tc_s=2.0)
    assert assert_grid_equals_pipeline(ds.split("train"), space, base) > 3


@pytest.mark.parametrize("timing", ["phat+integrated", "whitened_gcc+integrated"])
def test_integrated_stream_rows_equal_estimate(timing, kemar):
    rec = kemar.recordings[4]
    params = Params(timing=timing, frame_s=0.2, step=0.5, ear_distance_m=kemar.ear_distance_m)
    # The sum carries the whitening's float32 rounding from frame to frame.
    rtol = 1e-4 if timing.startswith("whitened") else 1e-5
    assert_stream_rows_equal_estimate(params, rec.audio[:, :8 * FS].float(), FS, rtol)


def test_integration_sums_the_confident_correlations_before_the_peak():
    """numpy: S_t = a S_(t-1) + (1 - a) w_t c_t / max|c_t|, w = 1 - 1 / peak ratio."""
    from torchdoa.functional.itd import gcc_phat, peak_lag

    audio = scene(0.0)
    frames = audio.unfold(-1, 3200, 1600).transpose(0, 1).contiguous()
    params = Params(timing="phat+integrated", frame_s=0.2, step=0.5, integrate_tc_s=0.5)
    track = Pipeline(params, FS, torch.float64).estimate(audio)
    a = math.exp(-0.1 / 0.5)
    max_lag = Pipeline(params, FS).max_lag
    corr = gcc_phat(frames, max_lag).numpy()
    s = np.zeros(corr.shape[1])
    ref = []
    for c in corr:
        s = a * s + (1 - a) * (1 - 1 / numpy_peak_ratio(c)) * c / (np.abs(c).max() + 1e-12)
        ref.append(float(peak_lag(torch.from_numpy(s))) / FS)
    np.testing.assert_allclose(track.itd.numpy(), ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name,timing,floor,floor_snr", [
    ("robot_noise.toml", "learned_phat", 0.0, 0.0),
    ("robot_noise_floor.toml", "learned_phat", 0.03, 0.0),
    ("robot_noise_agree.toml", "agree_phat_learned_phat", 0.03, 0.0),
    ("robot_noise_snr.toml", "agree_phat_learned_phat", 0.03, 2.0)])
def test_evaluate_robot_noise_config_on_the_example(name, timing, floor, floor_snr):
    """configs/robot_noise.toml (and its band-floored siblings) runs on the packaged
    example, the ear distance from the dataset or --ear-distance, and gives what the
    pipeline gives."""
    import json
    import subprocess
    import sys

    from conftest import CONFIGS

    from torchdoa.io.config import load_params
    from torchdoa.io.dataset import example_path, load_dataset

    ds = load_dataset(example_path())
    for extra, d in (([], ds.ear_distance_m), (["--ear-distance", "0.16"], 0.16)):
        out = subprocess.run([sys.executable, "-m", "torchdoa", "evaluate", "--config",
                              str(CONFIGS / name), "--json", *extra],
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        got = json.loads(out.stdout)
        params = load_params(CONFIGS / name).replace(ear_distance_m=d)
        assert (params.timing, params.confidence_timing, params.band_floor,
                params.band_floor_snr) == (timing, "own", floor, floor_snr)
        ref = Pipeline(params, ds.sample_rate).evaluate(ds.split("train"))
        assert [r["f1"] for r in got["recordings"]] == pytest.approx(
            [r.f1 for r in ref.recordings])


def numpy_peak_ratio(c: np.ndarray) -> float:
    """The peak over its strongest rival (a local maximum or an end), clamped to [1, 100]."""
    peak = c.max()
    rivals = [c[i] for i in range(len(c)) if i != c.argmax() and (
        i in (0, len(c) - 1) or (c[i] > c[i - 1] and c[i] >= c[i + 1]))]
    return float(np.clip(peak / max(max(rivals), peak / 100), 1, 100)) if peak > 0 else 1.0


@pytest.mark.parametrize("base", ["whitened_gcc", "snr_weighted_phat"])
def test_phat_or_a_timing_takes_phat_where_its_peak_ratio_is_high(base):
    """phat_or_<timing>: each frame's ITD is plain PHAT's where PHAT's peak ratio
    (recomputed in numpy) exceeds min_confidence, the base timing's run alone
    elsewhere; on the fan scene the base's noise estimate is the same as alone."""
    from torchdoa.functional.itd import gcc_phat

    audio = scene(0.0)
    frames = audio.double().unfold(-1, 3200, 1600).transpose(0, 1).contiguous()
    max_lag = Pipeline(Params(frame_s=0.2, step=0.5), FS).max_lag
    ratios = np.array([numpy_peak_ratio(c) for c in gcc_phat(frames, max_lag).numpy()])
    # The median ratio, so that both branches are taken.
    options = dict(frame_s=0.2, step=0.5, min_confidence=float(np.median(ratios)))
    sure = ratios > options["min_confidence"]
    assert 0 < sure.sum() < len(sure)
    both = Pipeline(Params(timing=f"phat_or_{base}", **options), FS, torch.float64).estimate(audio)
    phat = Pipeline(Params(timing="phat", **options), FS, torch.float64).estimate(audio)
    alone = Pipeline(Params(timing=base, **options), FS, torch.float64).estimate(audio)
    want = np.where(sure, phat.itd.numpy(), alone.itd.numpy())
    np.testing.assert_allclose(both.itd.numpy(), want, rtol=0, atol=1e-12)


def test_agree_phat_takes_phat_where_the_two_peaks_agree():
    """agree_phat_<timing>: each frame's ITD is plain PHAT's where its peak lag is within
    agree_lags of the base timing's (run alone), the base's elsewhere. whitened_gcc: on
    the fan scene it and PHAT agree on the noise alone and part from the talker's onset
    (the packaged network was not trained on this scene and agrees with PHAT throughout;
    its agree_phat runs in the stream test below)."""
    base = "whitened_gcc"
    audio = scene(0.0)
    options = dict(frame_s=0.2, step=0.5, agree_lags=1)
    both = Pipeline(Params(timing=f"agree_phat_{base}", **options), FS, torch.float64).estimate(audio)
    phat = Pipeline(Params(timing="phat", **options), FS, torch.float64).estimate(audio)
    alone = Pipeline(Params(timing=base, **options), FS, torch.float64).estimate(audio)
    agree = np.abs(phat.itd.numpy() - alone.itd.numpy()) * FS <= 1 + 1e-6
    assert 0 < agree.sum() < len(agree)  # both branches are taken
    want = np.where(agree, phat.itd.numpy(), alone.itd.numpy())
    np.testing.assert_allclose(both.itd.numpy(), want, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="agree_lags"):
        Params(agree_lags=-1)
    # Its confidence: the chosen correlation's peak ratio, or the base's on every frame.
    chosen = np.where(agree, phat.confidence.numpy(), alone.confidence.numpy())
    np.testing.assert_allclose(both.confidence.numpy(), chosen, rtol=1e-12)
    assert not np.allclose(chosen, alone.confidence.numpy())
    based = Pipeline(Params(timing=f"agree_phat_{base}", switch_confidence="base", **options), FS,
                     torch.float64).estimate(audio)
    np.testing.assert_allclose(based.itd.numpy(), both.itd.numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(based.confidence.numpy(), alone.confidence.numpy(), rtol=1e-12)
    with pytest.raises(ValueError, match="switch_confidence"):
        Params(switch_confidence="phat")
    # disagree_confidence s: where the two disagree the confidence r becomes 1 + s (r - 1);
    # the ITDs and the agreeing frames' confidences stay as they were.
    for switch, ref in (("chosen", chosen), ("base", alone.confidence.numpy())):
        shrunk = Pipeline(Params(timing=f"agree_phat_{base}", switch_confidence=switch,
                                 disagree_confidence=0.25, **options), FS, torch.float64).estimate(audio)
        np.testing.assert_allclose(shrunk.itd.numpy(), both.itd.numpy(), rtol=0, atol=0)
        np.testing.assert_allclose(shrunk.confidence.numpy(), np.where(agree, ref, 1 + 0.25 * (ref - 1)),
                                   rtol=1e-12)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="disagree_confidence"):
            Params(disagree_confidence=bad)


@pytest.mark.parametrize("timing,switch_confidence", [
    ("phat_or_whitened_gcc", "chosen"), ("phat_or_learned_phat", "base"),
    ("agree_phat_whitened_gcc", "chosen"), ("agree_phat_learned_phat", "chosen"),
    ("agree_phat_learned_phat", "base"), ("agree_phat_learned_phat", "shrunk")])
def test_phat_or_stream_rows_equal_estimate(timing, switch_confidence, kemar):
    rec = kemar.recordings[4]
    # "shrunk": the base's confidence with disagreeing frames' shrunk toward 1
    params = Params(timing=timing, frame_s=0.2, step=0.5, ear_distance_m=kemar.ear_distance_m,
                    switch_confidence="base" if switch_confidence == "shrunk" else switch_confidence,
                    disagree_confidence=0.5 if switch_confidence == "shrunk" else 1.0)
    # As for the bases alone: float32 noise sums, block against frame by frame.
    assert_stream_rows_equal_estimate(params, rec.audio[:, :8 * FS].float(), FS, 1e-4)
