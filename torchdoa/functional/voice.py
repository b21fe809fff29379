"""Frame selection: the power onset (Eq. 9), the Hilbert-envelope SRMR (Eq. 10) and
the ``low < r < high`` rule.

Both ratios use the mono mix ``m = (left + right) / 2`` of each frame.
"""
import math
from typing import List, Optional, Union

import torch
from torch import Tensor

from .framing import check_finite

# The ratios that the frames alone define, :func:`voice_ratio`'s methods (the registered
# selectors of :mod:`torchdoa.selectors` also need history windows, models, streams).
FRAME_VOICES = ("srmr", "po", "po_literal")
EPS = 1e-12
N_BANDS = 8
# An open upper threshold as a parameter: finite (as Params wants), float32's largest
# (float32 ratios compare with it), and every finite ratio lies below it, as below inf.
OPEN_HIGH = float(torch.finfo(torch.float32).max)


def mono_mix(frames: Tensor) -> Tensor:
    """``(..., 2, L) -> (..., L)``: the mean of the two channels."""
    if frames.dim() < 2 or frames.size(-2) != 2:
        raise ValueError(f"expected frames shaped (..., 2, L), got {list(frames.shape)}")
    return 0.5 * (frames[..., 0, :] + frames[..., 1, :])


def frame_power(frames: Tensor) -> Tensor:
    """Mean power of the mono mix, ``(..., frames, 2, L) -> (..., frames)``."""
    return mono_mix(frames).square().mean(-1)


def onset_ratio(power: Tensor) -> Tensor:
    """Ratio of each frame's power to the previous frame's, ``r_0 = 1``.

    ``0 / 0`` (silence after silence) is 1, no change; ``p / 0`` is ``inf``.

    Args:
        power: ``(..., frames)``.

    Returns:
        ``(..., frames)``.
    """
    if power.size(-1) == 0:
        return power
    cur = power[..., 1:]
    prev = power[..., :-1]
    pos = prev > 0
    ratio = cur / torch.where(pos, prev, torch.ones_like(prev))
    undefined = torch.where(cur > 0, torch.full_like(cur, math.inf), torch.ones_like(cur))
    ratio = torch.where(pos, ratio, undefined)
    return torch.cat([torch.ones_like(power[..., :1]), ratio], -1)


def power_onset_ratio(frames: Tensor) -> Tensor:
    """Power onset ``r_i = mean(m_i^2) / mean(m_{i-1}^2)`` over consecutive frames.

    Args:
        frames: ``(..., frames, 2, L)``, consecutive frames of one framing.

    Returns:
        ``(..., frames)``; ``r_0 = 1``. Autograd and TorchScript.
    """
    check_finite(frames, "frames")
    return onset_ratio(frame_power(frames))


def power_onset_literal_ratio(frames: Tensor, eps: float = EPS) -> Tensor:
    """Eq. 9 read literally: ``mean_j(m_{i,j}^2 / (m_{i-1,j}^2 + eps))``, ``r_0 = 1``.

    It divides by samples near zero, so it is large and erratic; an option only.

    ``(..., frames, 2, L) -> (..., frames)``.
    """
    check_finite(frames, "frames")
    sq = mono_mix(frames).square()
    if sq.size(-2) == 0:
        return sq.sum(-1)
    ratio = (sq[..., 1:, :] / (sq[..., :-1, :] + eps)).mean(-1)
    return torch.cat([torch.ones_like(ratio[..., :1]), ratio], -1)


def analytic_from_spectrum(spectrum: Tensor, n: int) -> Tensor:
    """Analytic signal from an ``n``-point ``rfft``: ``(..., n // 2 + 1) -> (..., n, 2)``.

    Positive frequencies doubled, DC (and Nyquist for even ``n``) kept, negative
    ones zero, as ``scipy.signal.hilbert``; returned as (real, imag) pairs.
    """
    bins = spectrum.size(-1)
    k = torch.arange(bins, device=spectrum.device)
    kept = (k == 0) | ((k == bins - 1) & (n % 2 == 0))
    # Built without in-place writes so that torch.export can serialise it.
    h = 2.0 - kept.to(spectrum.real.dtype)
    # ifft zero-pads the missing negative frequencies.
    return torch.view_as_real(torch.fft.ifft(spectrum * h, n=n))


def analytic_signal(x: Tensor) -> Tensor:
    """Analytic signal over the last dimension, ``(..., n) -> (..., n)`` complex."""
    return torch.view_as_complex(analytic_from_spectrum(torch.fft.rfft(x), x.size(-1)))


def hilbert_envelope(x: Tensor) -> Tensor:
    """``|analytic(x)|`` over the last dimension, ``(..., n) -> (..., n)``."""
    return hilbert_envelope_from_spectrum(x, torch.fft.rfft(x))


def modulation_bands(n_bands: int = N_BANDS, f_min: float = 4.0, f_max: float = 128.0,
                     q: float = 2.0) -> List[List[float]]:
    """Edges ``[f_lo, f_hi]`` in Hz of Falk et al. (2010)'s modulation bands.

    Centres ``f_k = f_min (f_max / f_min) ** (k / (n - 1))``, edges
    ``f_k (sqrt(1 + 1 / (4 Q^2)) -+ 1 / (2 Q))``.

    >>> [round(f, 3) for f in modulation_bands()[0]]
    [3.123, 5.123]
    """
    a = math.sqrt(1.0 + 1.0 / (4.0 * q * q))
    b = 1.0 / (2.0 * q)
    out: List[List[float]] = []
    for k in range(n_bands):
        fc = f_min * (f_max / f_min) ** (k / (n_bands - 1))
        out.append([fc * (a - b), fc * (a + b)])
    return out


def srmr_band_kernels(frame_length: int, sample_rate: float,
                      dtype: torch.dtype = torch.float32,
                      bands: Optional[List[List[float]]] = None) -> Tensor:
    """Matrix that maps an envelope's autocorrelation to its modulation band energies.

    With ``r[k] = sum_n e[n + k] e[n]`` the band integral of ``|E(f)|^2`` is exactly
    ``r[0] (f2 - f1) + sum_{k>=1} r[k] fs / (pi k) (sin(2 pi f2 k / fs) - sin(2 pi f1 k / fs))``.

    Returns:
        ``(L, bands)``, computed in float64 and cast to ``dtype``.
    """
    if bands is None:
        bands = modulation_bands()
    edges = torch.tensor(bands, dtype=torch.float64)
    k = torch.arange(1, frame_length, dtype=torch.float64)[:, None]
    w = 2.0 * math.pi * k / sample_rate
    rows = (torch.sin(w * edges[:, 1]) - torch.sin(w * edges[:, 0])) * (sample_rate / (math.pi * k))
    first = (edges[:, 1] - edges[:, 0])[None, :]
    return torch.cat([first, rows], 0).to(dtype)


def _is_smooth(n: int, primes: List[int]) -> bool:
    for p in primes:
        while n % p == 0:
            n = n // p
    return n == 1


def envelope_fft_length(frame_length: int) -> int:
    """A fast FFT size ``n >= 2L - 1`` for the envelope's autocorrelation.

    Any such ``n`` gives the linear autocorrelation at lags ``0..L-1`` exactly; the
    choice only sets the speed. Among the 11-smooth sizes up to 1/16 above ``2L - 1``
    the one with the most factors of two wins (MKL and pocketfft run those fastest:
    11264 = 2^10 11 in 0.29 ms against 0.74 ms for the 5-smooth 10935 = 3^7 5, at
    ``L = 5440``), else the smallest 5-smooth size.
    """
    lo = 2 * frame_length - 1
    best = 0
    best_twos = -1
    for n in range(lo, lo + lo // 16 + 1):
        if _is_smooth(n, [2, 3, 5, 7, 11]):
            twos = 0
            m = n
            while m % 2 == 0:
                m = m // 2
                twos += 1
            if twos > best_twos:
                best = n
                best_twos = twos
    if best > 0:
        return best
    n = lo
    while not _is_smooth(n, [2, 3, 5]):
        n += 1
    return n


def srmr_spectral_kernels(frame_length: int, sample_rate: float,
                          dtype: torch.dtype = torch.float32) -> Tensor:
    """Band kernels moved to the power spectrum of the envelope.

    The autocorrelation is ``irfft(|E_n|^2)`` (``n`` from :func:`envelope_fft_length`),
    a linear map, so ``r @ K = |E_n|^2 @ V`` with ``V = irfft-matrix @ K``: the inverse
    FFT per frame is folded into a fixed ``(n // 2 + 1, bands)`` matrix.
    """
    n = envelope_fft_length(frame_length)
    kern = srmr_band_kernels(frame_length, sample_rate, torch.float64)
    # V[f, b] = a_f / n * sum_k cos(2 pi f k / n) K[k, b] = a_f / n * Re rfft(K[:, b], n)[f]
    v = torch.fft.rfft(kern.T, n=n).real.T / n
    v[1:] *= 2.0
    if n % 2 == 0:
        v[-1] *= 0.5
    return v.to(dtype)


def hilbert_envelope_from_spectrum(x: Tensor, spectrum: Tensor) -> Tensor:
    """``|analytic(x)|`` from ``x`` and its ``rfft``: ``(..., n), (..., n // 2 + 1) -> (..., n)``.

    The analytic signal of :func:`analytic_from_spectrum` has real part ``x`` and
    imaginary part ``irfft(-j X)`` (DC and Nyquist drop out, as its ``h`` says), so
    one real inverse FFT of ``n`` replaces the complex one.
    """
    quadrature = torch.fft.irfft(torch.complex(spectrum.imag, -spectrum.real), n=x.size(-1))
    return (x.square() + quadrature.square()).sqrt()


def srmr_band_energies_from_spectrum(mono: Tensor, mono_spectrum: Tensor,
                                     spectral_kernels: Tensor) -> Tensor:
    """Band energies from the mono frames and their ``L``-point rfft.

    ``(..., L), (..., L // 2 + 1) complex -> (..., bands)``.
    """
    frame_length = mono.size(-1)
    env = hilbert_envelope_from_spectrum(mono, mono_spectrum)
    env = env - env.mean(-1, keepdim=True)
    spec = torch.view_as_real(torch.fft.rfft(env, n=envelope_fft_length(frame_length)))
    return (spec[..., 0].square() + spec[..., 1].square()) @ spectral_kernels


def srmr_band_energies(mono: Tensor, sample_rate: float,
                       spectral_kernels: Optional[Tensor] = None) -> Tensor:
    """Energies ``e_k`` of the envelope in the 8 modulation bands.

    Args:
        mono: ``(..., L)`` one frame per row.
        spectral_kernels: from :func:`srmr_spectral_kernels`, computed if None.

    Returns:
        ``(..., bands)``.
    """
    n = mono.size(-1)
    if spectral_kernels is None:
        spectral_kernels = srmr_spectral_kernels(n, sample_rate, mono.dtype).to(mono.device)
    return srmr_band_energies_from_spectrum(mono, torch.fft.rfft(mono), spectral_kernels)


def band_ratio(energies: Tensor) -> Tensor:
    """``(e_0 + .. + e_3) / (e_4 + .. + e_7)``; ``0 / 0`` (no modulation) is 0.

    ``(..., 8) -> (...)``.
    """
    half = energies.size(-1) // 2
    num = energies[..., :half].sum(-1)
    den = energies[..., half:].sum(-1)
    pos = den > 0
    ratio = num / torch.where(pos, den, torch.ones_like(den))
    undefined = torch.where(num > 0, torch.full_like(num, math.inf), torch.zeros_like(num))
    return torch.where(pos, ratio, undefined)


def srmr_ratio(frames: Tensor, sample_rate: float,
               kernels: Optional[Tensor] = None) -> Tensor:
    """Lightweight SRMR of each frame (Eq. 10).

    Args:
        frames: ``(..., frames, 2, L)`` (any leading dims; the last two are
            channel and time).

    Returns:
        ``(..., frames)``. Autograd and TorchScript.
    """
    check_finite(frames, "frames")
    return band_ratio(srmr_band_energies(mono_mix(frames), sample_rate, kernels))


def voice_ratio(frames: Tensor, sample_rate: float, method: str = "srmr",
                kernels: Optional[Tensor] = None) -> Tensor:
    """The frame-selection ratio by ``srmr``, ``po`` or ``po_literal``.

    ``(..., frames, 2, L) -> (..., frames)``; the power onsets compare consecutive
    frames along the ``frames`` dimension.
    """
    if method == "srmr":
        return srmr_ratio(frames, sample_rate, kernels)
    if method == "po":
        return power_onset_ratio(frames)
    if method == "po_literal":
        return power_onset_literal_ratio(frames)
    raise ValueError(f"voice method '{method}' is not a function of the frames alone: expected "
                     f"srmr, po or po_literal (srmr_causal, learned and silero run in the "
                     f"Pipeline)")


def _expand_thresholds(ratio: Tensor, threshold: Union[float, Tensor]) -> Tensor:
    if isinstance(threshold, Tensor):
        t = threshold.to(ratio.dtype)
        return t.reshape(list(t.shape) + [1] * ratio.dim())
    return torch.full((), threshold, dtype=ratio.dtype, device=ratio.device)


def select_frames(ratio: Tensor, low: Union[float, Tensor],
                  high: Union[float, Tensor]) -> Tensor:
    """Good frames, ``low < ratio < high``.

    Args:
        ratio: ``(..., frames)``.
        low, high: floats or tensors shaped ``(*P)`` (broadcast together), one
            (low, high) pair per entry.

    Returns:
        bool ``(*P, ..., frames)``; ``(..., frames)`` for float thresholds.
    """
    lo = _expand_thresholds(ratio, low)
    hi = _expand_thresholds(ratio, high)
    return (ratio > lo) & (ratio < hi)


def soft_select_frames(ratio: Tensor, low: Union[float, Tensor], high: Union[float, Tensor],
                       temperature: float = 0.1) -> Tensor:
    """Differentiable selection ``sigmoid((r - low) / T) sigmoid((high - r) / T)``.

    Shapes as :func:`select_frames`, values in ``(0, 1)``; tends to it as ``T -> 0``.
    Gradients reach the ratio and both thresholds. An infinite ratio gives 0.
    """
    lo = _expand_thresholds(ratio, low)
    hi = _expand_thresholds(ratio, high)
    finite = torch.isfinite(ratio)
    r = torch.where(finite, ratio, torch.zeros_like(ratio))
    w = torch.sigmoid((r - lo) / temperature) * torch.sigmoid((hi - r) / temperature)
    return torch.where(finite, w, torch.zeros_like(w))
