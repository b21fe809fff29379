import math

import numpy as np
import pytest
import scipy.signal as ss
import torch

from torchdoa import voice
from torchdoa.framing import frame_signal

FS = 16000


def test_hilbert_envelope_matches_scipy():
    x = torch.randn(3, 1001, dtype=torch.float64)
    for n in (1000, 1001):
        ref = np.abs(ss.hilbert(x[:, :n].numpy(), axis=-1))
        np.testing.assert_allclose(voice.hilbert_envelope(x[:, :n]).numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(voice.analytic_signal(x).numpy(), ss.hilbert(x.numpy(), axis=-1),
                               atol=1e-12)


def test_modulation_bands_falk():
    bands = voice.modulation_bands()
    centres = [4 * 32 ** (k / 7) for k in range(8)]
    for (lo, hi), fc in zip(bands, centres, strict=True):
        assert math.sqrt(lo * hi) == pytest.approx(fc)  # geometric centre
        assert hi - lo == pytest.approx(fc / 2)  # bandwidth fc / Q


def dtft_band_energies(env: np.ndarray, fs: float, df: float = 0.01) -> np.ndarray:
    """Direct numerical integral of |E(f)|^2 over each band (independent reference)."""
    e = env - env.mean()
    n = np.arange(len(e))
    out = []
    for lo, hi in voice.modulation_bands():
        f = np.linspace(lo, hi, int(np.ceil((hi - lo) / df)) + 1)  # exact band edges
        spec = np.exp(-2j * np.pi * np.outer(f, n) / fs) @ e
        out.append(np.trapezoid(np.abs(spec) ** 2, f))
    return np.array(out)


@pytest.mark.parametrize("length", [1600, 2401])
def test_band_energies_match_dtft(length):
    rng = np.random.default_rng(4)
    t = np.arange(length) / FS
    carrier = rng.standard_normal(length)
    mono = carrier * (1 + 0.8 * np.sin(2 * np.pi * 6 * t)) + 0.3 * np.sin(2 * np.pi * 40 * t)
    got = voice.srmr_band_energies(torch.from_numpy(mono)[None], FS)[0].numpy()
    env = np.abs(ss.hilbert(mono))
    ref = dtft_band_energies(env, FS)
    assert np.max(np.abs(got - ref) / ref) < 1e-4


def test_srmr_ratio_definition_and_silence():
    fr = torch.randn(3, 2, 1600, dtype=torch.float64)
    e = voice.srmr_band_energies(voice.mono_mix(fr), FS)
    ratio = voice.srmr_ratio(fr, FS)
    torch.testing.assert_close(ratio, e[:, :4].sum(-1) / e[:, 4:].sum(-1))
    silent = torch.zeros(2, 2, 1600)
    assert torch.equal(voice.srmr_ratio(silent, FS), torch.zeros(2))
    const = torch.ones(2, 2, 1600)
    assert torch.equal(voice.srmr_ratio(const, FS), torch.zeros(2))


def test_power_onset_hand_made():
    # mono of frame i is a constant a_i: power a_i^2
    amps = [1.0, 2.0, 2.0, 0.5, 0.0, 0.0, 3.0]
    fr = torch.tensor(amps, dtype=torch.float64)[:, None, None].expand(-1, 2, 10)
    r = voice.power_onset_ratio(fr)
    expected = [1.0, 4.0, 1.0, 0.0625, 0.0, 1.0, math.inf]
    assert r.tolist() == expected


def test_power_onset_literal():
    fr = torch.tensor([[1.0, 2.0], [2.0, 2.0]], dtype=torch.float64)[:, None, :].expand(-1, 2, -1)
    r = voice.power_onset_literal_ratio(fr)
    assert r[0] == 1.0
    assert float(r[1]) == pytest.approx((4 / 1 + 4 / 4) / 2)


def test_power_onset_consecutive_frames():
    x = torch.randn(2, 8000, dtype=torch.float64)
    fr = frame_signal(x, 800, 400)
    m = fr.mean(-2)
    p = (m ** 2).mean(-1)
    r = voice.power_onset_ratio(fr)
    torch.testing.assert_close(r[1:], p[1:] / p[:-1])


def test_nan_rejected():
    fr = torch.randn(2, 2, 100)
    fr[1, 0, 5] = float("inf")
    for m in voice.FRAME_VOICES:
        with pytest.raises(ValueError, match="NaN or infinite"):
            voice.voice_ratio(fr, FS, m)


def test_select_frames_broadcast():
    r = torch.tensor([[0.5, 1.5, 3.0, 8.0], [2.0, 2.0, 9.0, 1.0]])
    low = torch.tensor([1.0, 2.0, 0.0])
    high = torch.tensor([7.0, 9.0, 2.0])
    got = voice.select_frames(r, low, high)
    assert got.shape == (3, 2, 4)
    for i in range(3):
        assert torch.equal(got[i], (r > low[i]) & (r < high[i]))
    assert torch.equal(voice.select_frames(r, 1.0, 7.0), (r > 1) & (r < 7))


def test_soft_select_gradients_reach_thresholds():
    r = torch.tensor([0.5, 1.5, 3.0, 8.0, math.inf], dtype=torch.float64)
    low = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    high = torch.tensor(7.0, dtype=torch.float64, requires_grad=True)
    w = voice.soft_select_frames(r, low, high, 0.01)
    assert torch.allclose(w, voice.select_frames(r, 1.0, 7.0).double(), atol=1e-6)
    assert float(w[-1].detach()) == 0.0
    assert torch.autograd.gradcheck(
        lambda lo, hi, rr: voice.soft_select_frames(rr, lo, hi, 0.5),
        (low, high, r[:4].clone().requires_grad_()))


def test_gradcheck_ratios():
    fr = torch.randn(3, 2, 64, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: voice.srmr_ratio(f, 1000.0), (fr,))
    assert torch.autograd.gradcheck(voice.power_onset_ratio, (fr,))


def test_torchscript():
    fr = torch.randn(4, 2, 1600)
    s = torch.jit.script(voice.srmr_ratio)
    torch.testing.assert_close(s(fr, 16000.0, None), voice.srmr_ratio(fr, 16000.0))
    s = torch.jit.script(voice.voice_ratio)
    torch.testing.assert_close(s(fr, 16000.0, "po", None), voice.power_onset_ratio(fr))
    s = torch.jit.script(voice.select_frames)
    r = torch.rand(10) * 10
    assert torch.equal(s(r, 1.5, 7.0), voice.select_frames(r, 1.5, 7.0))
