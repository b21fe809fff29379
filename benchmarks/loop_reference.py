"""The baseline the benchmarks compare against: the pipeline written the way a
researcher would, one frame at a time with numpy FFTs and scipy.signal.hilbert."""
import numpy as np
import scipy.signal as ss
from scipy.optimize import brentq


def band_edges():
    """Falk et al.'s 8 modulation bands (Q = 2, 4 to 128 Hz), ``(lo, hi)`` in Hz."""
    out = []
    for j in range(8):
        fc = 4 * 32 ** (j / 7)
        out.append((fc * (np.sqrt(1 + 1 / 16) - 0.25), fc * (np.sqrt(1 + 1 / 16) + 0.25)))
    return out


def band_kernels(L: int, fs: float) -> np.ndarray:
    """(L, 8) closed-form band integrals over the envelope autocorrelation."""
    k = np.arange(1, L)
    cols = []
    for lo, hi in band_edges():
        cols.append(np.concatenate([[hi - lo], fs / (np.pi * k) * (np.sin(2 * np.pi * hi * k / fs)
                                                                   - np.sin(2 * np.pi * lo * k / fs))]))
    return np.stack(cols, 1)


def dtft_bands(L: int, fs: float, df: float = 0.25):
    """Per band, the DTFT matrix sampled every ``df`` Hz and its trapezoid weights
    (METHOD.md: 'sampling the DTFT at 0.25 Hz or finer is accurate enough')."""
    out = []
    n = np.arange(L)
    for lo, hi in band_edges():
        f = np.linspace(lo, hi, int(np.ceil((hi - lo) / df)) + 1)
        w = np.full(len(f), f[1] - f[0])
        w[[0, -1]] *= 0.5
        out.append((np.exp(-2j * np.pi * np.outer(f, n) / fs), w))
    return out


def padded_bands(L: int, fs: float, df: float = 0.25):
    """For ``srmr="dtft_fft"``: the FFT length that samples the DTFT every ``df`` Hz,
    the bins kept and, per band, the trapezoid abscissae (the band's ends interpolated)."""
    n = int(round(fs / df))
    f = np.arange(n // 2 + 1) * fs / n
    out = []
    for lo, hi in band_edges():
        out.append(np.concatenate([[lo], f[(f > lo) & (f < hi)], [hi]]))
    top = int(np.ceil(max(b[-1] for b in out) / (fs / n))) + 2
    return n, f[:top], out


def frame_loop(audio: np.ndarray, fs: int, L: int, H: int, K: int, D: float, c: float = 343.0,
               low: float = 1.5, high: float = 7.0, kernels=None, srmr: str = "closed_form"):
    """GCC-PHAT ITD, Woodworth azimuth and SRMR ratio for every frame, one at a time.

    ``srmr="dtft"`` integrates the envelope's DTFT sampled at 0.25 Hz (the direct
    reading of METHOD.md) by a matrix per band; ``"dtft_fft"`` samples the same DTFT
    with one zero-padded FFT (``kernels`` from :func:`padded_bands`); ``"closed_form"``
    uses the FFT autocorrelation and the closed-form band kernels, a loop that already
    knows the library's shortcut.

    Returns an array (frames, 4): ITD s, azimuth rad, ratio, good.
    """
    if kernels is None:
        kernels = {"closed_form": band_kernels, "dtft": dtft_bands,
                   "dtft_fft": padded_bands}[srmr](L, fs)
    out = []
    bound = np.pi / 2 + 1
    for start in range(0, audio.shape[1] - L + 1, H):
        fr = audio[:, start:start + L]
        x = np.fft.rfft(fr[0], 2 * L)
        y = np.fft.rfft(fr[1], 2 * L)
        g = x * np.conj(y)
        r = np.fft.irfft(g / (np.abs(g) + 1e-12), 2 * L)
        corr = np.concatenate([r[-K:], r[:K + 1]])[::-1]
        i = int(np.argmax(corr))
        lag = float(i - K)
        if 0 < i < 2 * K:
            d = corr[i - 1] - 2 * corr[i] + corr[i + 1]
            if d < 0:
                lag += 0.5 * (corr[i - 1] - corr[i + 1]) / d
        tau = lag / fs
        u = float(np.clip(2 * c * tau / D, -bound, bound))
        theta = brentq(lambda t, u=u: t + np.sin(t) - u, -np.pi / 2, np.pi / 2)
        env = np.abs(ss.hilbert(fr.mean(0)))
        env = env - env.mean()
        if srmr == "dtft_fft":
            n_fft, f, grids = kernels
            power = np.abs(np.fft.rfft(env, n_fft)[:len(f)]) ** 2
            e = np.array([np.trapezoid(np.interp(g, f, power), g) for g in grids])
        elif srmr == "closed_form":
            spec = np.fft.rfft(env, 2 * L)
            ac = np.fft.irfft(np.abs(spec) ** 2, 2 * L)[:L]
            e = ac @ kernels
        else:
            e = np.array([np.abs(m @ env) ** 2 @ w for m, w in kernels])
        ratio = e[:4].sum() / e[4:].sum()
        out.append((tau, theta, ratio, low < ratio < high))
    return np.array(out)
