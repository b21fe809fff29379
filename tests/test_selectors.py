"""The selectors beyond the paper's: causal SRMR, silero-vad, the learned selector, and
the learnable phat_beta weighting they may run with."""
import math

import numpy as np
import pytest
import torch
from scipy.signal import hilbert
from test_voice import dtft_band_energies

from torchdoa.config import Params, SearchSpace
from torchdoa.dataset import example_path, load_dataset
from torchdoa.framing import history_frames
from torchdoa.itd import gcc
from torchdoa.learn import train_selector
from torchdoa.pipeline import Pipeline
from torchdoa.search import grid_search, threshold_pairs
from torchdoa.selector import (
    FEATURES,
    FrameSelector,
    load_selector,
    save_selector,
    selector_probability,
)
from torchdoa.vad import frame_speech_probability, silero_ratio

FS = 16000


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_history_frames_end_with_each_frame():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.standard_normal(1000))
    h = history_frames(x, 100, 37, 250)
    n = (1000 - 100) // 37 + 1
    assert h.shape == (n, 250)
    padded = np.concatenate([np.zeros(150), x.numpy()])
    for i in range(n):
        np.testing.assert_array_equal(h[i].numpy(), padded[i * 37: i * 37 + 250])
    with pytest.raises(ValueError, match="shorter than the frame"):
        history_frames(x, 100, 37, 50)


def numpy_srmr(mono: np.ndarray, fs: float) -> float:
    """SRMR of one window by scipy's Hilbert envelope and a direct DTFT integral."""
    e = dtft_band_energies(np.abs(hilbert(mono)), fs, df=0.05)
    return e[:4].sum() / e[4:].sum()


def test_causal_srmr_is_the_srmr_of_the_history_window(example):
    rec = example.recordings[0]
    audio = rec.audio[:, : 4 * FS].double()
    p = Params(voice="srmr_causal", frame_s=0.2, step=0.9, history_s=0.5)
    _, ratio = Pipeline(p, FS, torch.float64).features(audio)
    mono = 0.5 * (audio[0] + audio[1]).numpy()
    L, H, W = 3200, 2880, 8000
    padded = np.concatenate([np.zeros(W - L), mono])
    for i in (0, 2, 5, len(ratio) - 1):
        ref = numpy_srmr(padded[i * H: i * H + W], FS)
        assert float(ratio[i]) == pytest.approx(ref, rel=1e-3)
    # With a history no longer than the frame it is the paper's SRMR.
    _, plain = Pipeline(p.replace(voice="srmr"), FS, torch.float64).features(audio)
    _, short = Pipeline(p.replace(history_s=0.1), FS, torch.float64).features(audio)
    torch.testing.assert_close(short, plain)


def test_phat_beta_against_numpy():
    rng = np.random.default_rng(1)
    frames = rng.standard_normal((3, 2, 400))
    beta = np.array([1.0, 0.3, 0.0, 0.7])
    got = gcc(torch.from_numpy(frames), 10, "phat_beta", beta=torch.from_numpy(beta)).numpy()
    n = 800
    X = np.fft.rfft(frames[:, 0], n)
    Y = np.fft.rfft(frames[:, 1], n)
    G = X * np.conj(Y)
    bins = G.shape[-1]
    b = beta[(np.arange(bins) * len(beta)) // bins]
    corr = np.fft.irfft(G / (np.abs(G) + 1e-12) ** b, n)
    # lag j: c[j] = sum_n left[n] right[n + j] = irfft(G)[-j mod n]
    ref = np.stack([corr[:, (-j) % n] for j in range(-10, 11)], -1)
    np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-9)
    t = torch.from_numpy(frames)
    torch.testing.assert_close(gcc(t, 10, "phat_beta", beta=torch.ones(4, dtype=torch.float64)),
                               gcc(t, 10, "phat"))
    torch.testing.assert_close(gcc(t, 10, "phat_beta", beta=torch.zeros(4, dtype=torch.float64)),
                               gcc(t, 10, "cc"))


def test_phat_beta_needs_its_exponents():
    with pytest.raises(ValueError, match="phat_beta"):
        Params(timing="phat_beta")


def test_frame_speech_probability_by_hand():
    rng = np.random.default_rng(2)
    probs = torch.from_numpy(rng.random(40))
    L, H, n_frames = 1700, 900, 20
    got = frame_speech_probability(probs, 512, L, H, n_frames).numpy()
    for i in range(n_frames):
        s = i * H
        inside = [j for j in range(40) if j * 512 >= s and (j + 1) * 512 <= s + L]
        assert got[i] == pytest.approx(np.mean(probs.numpy()[inside]))
    # A frame shorter than two chunks takes the last chunk that ends inside it.
    short = frame_speech_probability(probs, 512, 600, 300, 4).numpy()
    np.testing.assert_allclose(short, [probs[0], probs[0], probs[1], probs[1]])


def test_silero_finds_the_labelled_speech(example):
    rec = example.recordings[0]
    p = Params(voice="silero", frame_s=0.2, step=0.5)
    pipe = Pipeline(p, FS)
    ratio = silero_ratio(rec.audio, FS, pipe.frame_length, pipe.hop)
    track = pipe.estimate(rec.audio)
    torch.testing.assert_close(track.ratio, ratio.float())
    from torchdoa.metrics import label_frames

    lab = rec.labels
    speech, _ = label_frames(track.times, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                             lab.azimuth_end_deg)
    assert float(ratio[speech].mean()) > 0.6
    assert float(ratio[~speech].mean()) < 0.3
    with pytest.raises(ValueError, match="16000 or 8000"):
        silero_ratio(rec.audio, 44100, 4410, 2205)


def test_selector_probability_is_the_mlp():
    torch.manual_seed(0)
    sel = FrameSelector(len(FEATURES), 16)
    sel.mean.normal_()
    sel.std.uniform_(0.5, 2.0)
    x = torch.randn(50, len(FEATURES))
    ref = torch.sigmoid(sel.net((x - sel.mean) / sel.std)).squeeze(-1)
    torch.testing.assert_close(selector_probability(x, sel.weight_list()), ref)
    torch.testing.assert_close(sel(x), ref)


def test_selector_save_load(tmp_path):
    sel = FrameSelector(len(FEATURES), 8)
    path = tmp_path / "s.pt"
    save_selector(sel, path, {"note": "test"})
    x = torch.randn(5, len(FEATURES))
    torch.testing.assert_close(load_selector(path)(x), sel(x))
    torch.save({"state_dict": sel.state_dict(), "hidden": 8, "features": ["a"], "meta": {}},
               tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="features"):
        load_selector(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not found"):
        load_selector(tmp_path / "missing.pt")
    packaged = load_selector()
    assert 1000 <= sum(p.numel() for p in packaged.parameters()) <= 10000


def test_train_selector_learns_a_rule():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(3000, len(FEATURES), generator=gen) * 3 + 1
    y = ((x[:, 0] > 1) & (x[:, 10] < 2)).float()
    sel = train_selector(x, y, hidden=16, epochs=300)
    xt = torch.randn(1000, len(FEATURES), generator=gen) * 3 + 1
    yt = ((xt[:, 0] > 1) & (xt[:, 10] < 2)).float()
    with torch.no_grad():
        acc = ((sel(xt) > 0.5).float() == yt).float().mean()
    assert acc > 0.95
    with pytest.raises(ValueError, match="no frames"):
        train_selector(x[:0], y[:0])


def test_learned_selector_ratio_is_a_probability(example):
    rec = example.recordings[0]
    track = Pipeline(Params(voice="learned", low=0.5, high=2.0), FS).estimate(rec.audio)
    assert bool(((track.ratio >= 0) & (track.ratio <= 1)).all())
    assert 0 < int(track.good.sum()) < len(track)


def test_grid_with_the_new_selectors_equals_single_evaluation(example):
    recs = example.split("train")
    space = SearchSpace(voice=("srmr_causal", "learned", "silero"), timing=("phat",),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(0.2, 1.4, 0.6), high=(0.8, 2.0, 0.6))
    D = example.ear_distance_m
    res = grid_search(recs, space, Params(ear_distance_m=D, history_s=0.45), dtype=torch.float64,
                      progress=False, keep_all="joint")
    n_finite = 0
    for vi, v in enumerate(res.voices):
        for fi, f in enumerate(res.frames):
            for si, s in enumerate(res.steps):
                for pi, (lo, hi) in enumerate(threshold_pairs(space).tolist()):
                    p = Params(voice=v, frame_s=f, step=s, low=lo, high=hi, ear_distance_m=D,
                               history_s=0.45)
                    ref = Pipeline(p, FS, torch.float64).evaluate(recs).objectives["joint"]
                    got = float(res.all_values[vi, 0, fi, si, pi])
                    if math.isinf(ref):
                        assert math.isinf(got)
                    else:
                        n_finite += 1
                        assert got == pytest.approx(ref, rel=1e-6)
    assert n_finite > 20
