import numpy as np
import pytest
import scipy.signal as ss
import torch
from conftest import stereo_with_delay
from hypothesis import given, settings
from hypothesis import strategies as st

from torchdoa import itd
from torchdoa.features import frame_features
from torchdoa.framing import frame_signal

METHODS = ["xcorr", "cc", "phat", "scot"]
FS = 16000
L = 5440  # 0.34 s


def _frames(x, length=L, hop=L):
    return frame_signal(x, length, hop)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("source", ["noise", "speech"])
def test_fractional_delay_recovered(method, source, request):
    rng = np.random.default_rng(1)
    src = rng.standard_normal(FS) if source == "noise" else request.getfixturevalue("speech")
    for delay in np.linspace(-10, 10, 17):
        x = stereo_with_delay(src[:L * 2], delay, 20.0, rng)
        # a lag range wider than the delays, so +-10 is not at the range's end
        tau = itd.itd(_frames(x), FS, 12, method)
        assert torch.all((tau * FS - delay).abs() < 0.2), (delay, tau * FS)


def test_sign_left_first_is_positive():
    rng = np.random.default_rng(0)
    src = rng.standard_normal(L)
    x = torch.from_numpy(np.stack([src[5:], src[:-5]]))  # right hears 5 samples later
    for m in METHODS:
        assert float(itd.itd(x[None], FS, 10, m)) == pytest.approx(5 / FS, abs=0.05 / FS)


def test_xcorr_matches_scipy():
    rng = np.random.default_rng(2)
    fr = torch.from_numpy(rng.standard_normal((3, 2, 400)))
    k = 9
    got = itd.xcorr(fr, k).numpy()
    for i in range(3):
        full = ss.correlate(fr[i, 1].numpy(), fr[i, 0].numpy(), mode="full")
        lags = ss.correlation_lags(400, 400, mode="full")
        ref = full[(lags >= -k) & (lags <= k)]
        np.testing.assert_allclose(got[i], ref, rtol=1e-10, atol=1e-10)


def numpy_gcc(frame: np.ndarray, k: int, weighting: str, w: int = 4) -> np.ndarray:
    """An independent per-frame GCC, written from METHOD.md with numpy."""
    n = 2 * frame.shape[-1]
    x = np.fft.rfft(frame[0], n)
    y = np.fft.rfft(frame[1], n)
    g = x * np.conj(y)
    if weighting == "phat":
        g = g / (np.abs(g) + 1e-12)
    elif weighting == "scot":
        def smooth(p):
            kern = np.ones(2 * w + 1)
            return np.convolve(p, kern, "same") / np.convolve(np.ones_like(p), kern, "same")
        g = g / (np.sqrt(smooth(np.abs(x) ** 2) * smooth(np.abs(y) ** 2)) + 1e-12)
    r = np.fft.irfft(g, n)
    return np.array([r[(-j) % n] for j in range(-k, k + 1)])


@pytest.mark.parametrize("weighting", ["cc", "phat", "scot"])
def test_gcc_matches_numpy_loop(weighting):
    rng = np.random.default_rng(3)
    fr = torch.from_numpy(rng.standard_normal((4, 2, 777)))
    got = itd.gcc(fr, 10, weighting).numpy()
    for i in range(4):
        np.testing.assert_allclose(got[i], numpy_gcc(fr[i].numpy(), 10, weighting),
                                   rtol=1e-9, atol=1e-9)


def test_cc_equals_xcorr():
    fr = torch.randn(5, 2, 640, dtype=torch.float64)
    torch.testing.assert_close(itd.gcc(fr, 10, "cc"), itd.xcorr(fr, 10), rtol=1e-9, atol=1e-9)


def test_peak_lag_parabola():
    lags = torch.arange(-5, 6, dtype=torch.float64)
    corr = -(lags - 1.3) ** 2
    assert float(itd.peak_lag(corr)) == pytest.approx(1.3, abs=1e-12)
    edge = -(lags - 7.0) ** 2  # peak beyond the range: no refinement at |k| = K
    assert float(itd.peak_lag(edge)) == 5.0
    flat = torch.zeros(11, dtype=torch.float64)
    assert float(itd.peak_lag(flat)) == 0.0


def test_silent_frames_defined():
    fr = torch.zeros(3, 2, 800)
    for m in METHODS:
        tau = itd.itd(fr, FS, 10, m)
        assert torch.equal(tau, torch.zeros(3))
    const = torch.ones(2, 2, 800)
    for m in METHODS:
        assert torch.isfinite(itd.itd(const, FS, 10, m)).all()


def test_bad_input_errors():
    fr = torch.randn(2, 2, 800)
    fr[0, 1, 3] = float("nan")
    for m in METHODS:
        with pytest.raises(ValueError, match="NaN"):
            itd.correlate(fr, 10, m)
    with pytest.raises(ValueError, match="lag range"):
        itd.correlate(torch.randn(2, 2, 8), 10, "phat")
    with pytest.raises(ValueError, match="unknown timing"):
        itd.correlate(torch.randn(2, 2, 80), 10, "music")


def test_max_lag():
    assert itd.max_lag(0.18, 16000) == 10
    assert itd.max_itd(0.18) == pytest.approx(0.18 * (np.pi / 2 + 1) / 686)


@settings(max_examples=25, deadline=None)
@given(batch=st.lists(st.integers(1, 3), min_size=0, max_size=2),
       length=st.integers(40, 300), k=st.integers(0, 12),
       method=st.sampled_from(METHODS), delay=st.integers(-12, 12))
def test_batched_equals_itemwise_and_integer_delay(batch, length, k, method, delay):
    g = torch.Generator().manual_seed(length * 31 + k)
    fr = torch.randn(*batch, 2, length + 2 * 12, generator=g, dtype=torch.float64)
    # an exact integer delay: right = left shifted
    fr[..., 1, :] = torch.roll(fr[..., 0, :], delay, -1)
    fr = fr[..., 12:12 + length]
    corr = itd.correlate(fr, k, method)
    assert corr.shape == (*batch, 2 * k + 1)
    flat = fr.reshape(-1, 2, length)
    each = torch.stack([itd.correlate(f, k, method) for f in flat]) if flat.shape[0] else None
    if each is not None:
        torch.testing.assert_close(corr.reshape(-1, 2 * k + 1), each, rtol=1e-9, atol=1e-9)
    if abs(delay) < k and length > 4 * abs(delay) + 20:
        lag = itd.peak_lag(corr)
        assert torch.all((lag - delay).abs() < 0.5)


def test_frame_features_share_spectra_same_result():
    x = torch.randn(2, 16000, dtype=torch.float64)
    fr = frame_signal(x, 1600, 800)
    for m in METHODS:
        tau, _ = frame_features(fr, FS, 10, m, "srmr", block=3)
        torch.testing.assert_close(tau, itd.itd(fr, FS, 10, m), rtol=1e-9, atol=1e-12)


def test_torchscript_matches_eager():
    fr = torch.randn(4, 2, 1000)
    for fn in (itd.xcorr, itd.gcc_phat, itd.gcc_scot):
        scripted = torch.jit.script(fn)
        torch.testing.assert_close(scripted(fr, 10), fn(fr, 10))
    s = torch.jit.script(itd.itd)
    torch.testing.assert_close(s(fr, 16000.0, 10, "scot", 4), itd.itd(fr, 16000.0, 10, "scot"))
    s = torch.jit.script(itd.soft_peak_lag)
    c = itd.gcc_phat(fr, 10)
    torch.testing.assert_close(s(c, 0.05), itd.soft_peak_lag(c, 0.05))


@pytest.mark.parametrize("weighting", ["cc", "phat", "scot"])
def test_gradcheck_gcc(weighting):
    fr = torch.randn(2, 2, 24, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: itd.gcc(f, 3, weighting), (fr,))


def test_gradcheck_xcorr_and_peaks():
    fr = torch.randn(2, 2, 24, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: itd.xcorr(f, 3), (fr,))
    corr = torch.tensor([[0.1, 0.5, 1.0, 0.7, 0.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(itd.peak_lag, (corr,))
    assert torch.autograd.gradcheck(lambda c: itd.soft_peak_lag(c, 0.3), (corr,))


def test_soft_peak_tends_to_peak():
    lags = torch.arange(-10, 11, dtype=torch.float64)
    corr = torch.exp(-((lags - 4) ** 2))
    assert float(itd.soft_peak_lag(corr, 0.01)) == pytest.approx(4.0, abs=1e-6)


def numpy_peak_ratio(c: np.ndarray, max_ratio: float = 100.0) -> float:
    """Peak over its strongest rival (another local maximum or a range end), by loops."""
    n = len(c)
    main = int(np.argmax(c))
    rivals = [c[i] for i in range(n) if i != main and (
        i in (0, n - 1) or (c[i] > c[i - 1] and c[i] >= c[i + 1]))]
    peak = c[main]
    if peak <= 0:
        return 1.0
    second = max(max(rivals), peak / max_ratio)
    return float(np.clip(peak / second, 1.0, max_ratio))


def test_peak_ratio_against_loops():
    rng = np.random.default_rng(3)
    corr = rng.standard_normal((200, 17)).cumsum(-1) * 0.1 + 0.3
    got = itd.peak_ratio(torch.from_numpy(corr))
    ref = [numpy_peak_ratio(c) for c in corr]
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12)
    hand = torch.tensor([[0.0, 1, 3, 1, 0, 2, 0],   # rival 2 at lag +2: 3 / 2
                         [0, 0, 0, 0, 0, 0, 0],     # silence
                         [1, 2, 4, 2, 1, 0.5, 0.1]])  # rival: the left end, 1
    torch.testing.assert_close(itd.peak_ratio(hand), torch.tensor([1.5, 1.0, 4.0]))


def test_peak_ratio_separates_one_source_from_two(speech):
    """One delayed talker gives a confident PHAT peak; two equal talkers at other
    delays give two equal peaks, a ratio near 1."""
    rng = np.random.default_rng(0)
    L, K = 4096, 12
    one = stereo_with_delay(speech[:L], 3.0, 30.0, rng).unsqueeze(0)
    other = np.roll(speech, 5000)[:L]
    other = other * np.sqrt(np.mean(speech[:L] ** 2) / np.mean(other ** 2))
    two = (stereo_with_delay(speech[:L], -6.0, 30.0, rng)
           + stereo_with_delay(other, 6.0, 30.0, rng)).unsqueeze(0)
    r_one = float(itd.peak_ratio(itd.gcc_phat(one, K)))
    r_two = float(itd.peak_ratio(itd.gcc_phat(two, K)))
    assert r_one > 10.0 and r_two < 2.0


def test_frequency_band_limits_the_correlation_to_its_bins():
    from torchdoa.functional.itd import frequency_band, gcc_from_spectra, lag_basis

    rng = np.random.default_rng(5)
    fr = rng.standard_normal((3, 2, 600))
    n, fs = 1200, 48000
    band = frequency_band(n, fs, 300.0, 8000.0)
    f = np.fft.rfftfreq(n, 1 / fs)
    np.testing.assert_array_equal(band.numpy(), ((f >= 300) & (f <= 8000)).astype(float))
    np.testing.assert_array_equal(frequency_band(n, fs).numpy(), np.ones(n // 2 + 1))
    # The band up to Nyquist keeps the Nyquist bin at a frame size where fs / n rounds up.
    assert frequency_band(10880, 16000).all() and frequency_band(10880, 16000, 100.0)[-1] == 1
    spectra = itd.frame_spectra(torch.from_numpy(fr))
    got = gcc_from_spectra(spectra, lag_basis(n, 10, torch.float64, band), "phat").numpy()
    for i in range(3):
        x, y = np.fft.rfft(fr[i, 0], n), np.fft.rfft(fr[i, 1], n)
        g = x * np.conj(y)
        g = np.where((f >= 300) & (f <= 8000), g / (np.abs(g) + 1e-12), 0.0)
        r = np.fft.irfft(g, n)
        np.testing.assert_allclose(got[i], [r[(-j) % n] for j in range(-10, 11)], rtol=1e-9, atol=1e-12)
    # gcc takes the band too, as the pipeline's basis does.
    np.testing.assert_allclose(itd.gcc(torch.from_numpy(fr), 10, "phat", band=band).numpy(), got,
                               rtol=1e-12, atol=1e-15)
    for lo, hi in ((0.0, 30000.0), (9000.0, 8000.0), (-1.0, 0.0)):
        with pytest.raises(ValueError, match="band"):
            frequency_band(n, fs, lo, hi)
    with pytest.raises(ValueError, match="no frequency bin"):
        frequency_band(n, fs, 100.0, 110.0)


@pytest.mark.parametrize("timing", ["phat", "scot", "whitened_gcc"])
def test_a_band_finds_a_talker_whose_upper_band_holds_only_noise(timing):
    """At 48 kHz, a talker band-limited to 6 kHz at a known delay, and above 9 kHz only a
    faint hiss common to both channels (lag 0, as crosstalk on a shared converter gives),
    30 dB below the talker: PHAT's equal weight per bin hands the hiss's bins, two thirds
    of the band, the peak; summed below 8 kHz the talker's delay comes back."""
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.io.config import Params

    fs, delay = 48000, 12
    rng = np.random.default_rng(7)
    src = ss.sosfiltfilt(ss.butter(8, 6000, fs=fs, output="sos"), rng.standard_normal(3 * fs))
    hiss = ss.sosfiltfilt(ss.butter(8, 9000, "highpass", fs=fs, output="sos"),
                          rng.standard_normal(3 * fs - delay))
    # tau > 0 when the left ear hears it first: the left channel leads by `delay` samples.
    audio = np.stack([src[delay:], src[:-delay]]) + 0.03 * hiss * src.std() / hiss.std()
    audio = torch.from_numpy(audio + 1e-4 * src.std() * rng.standard_normal(audio.shape))
    broad = Pipeline(Params(timing=timing), fs).estimate(audio)
    band = Pipeline(Params(timing=timing, max_freq_hz=8000.0), fs).estimate(audio)
    assert torch.all((band.itd * fs - delay).abs() < 0.5), band.itd * fs
    if timing != "whitened_gcc":  # whose noise estimate already takes the hiss from some frames
        assert torch.all((broad.itd * fs).abs() < 0.5), broad.itd * fs
    else:
        assert torch.sum((broad.itd * fs).abs() < 0.5) >= 3, broad.itd * fs
    with pytest.raises(ValueError, match="Nyquist"):
        Pipeline(Params(timing=timing, max_freq_hz=30000.0), fs)
