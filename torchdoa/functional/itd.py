"""Interaural time difference: cross-correlation over lags and its peak.

The correlation over the integer lags ``j = -K..K`` is laid out so that index
``i`` holds lag ``j = i - K`` and ``c[j] = sum_n left[n] * right[n + j]``: a peak
at ``j > 0`` means the right ear hears the sound ``j`` samples after the left ear,
so ``tau > 0`` for a talker on the left (``../shared/METHOD.md``).

Methods: ``xcorr`` (time domain), and the generalised cross-correlations (Eq. 3)
``cc`` (Eq. 4, equal to ``xcorr``), ``phat`` (Eq. 5) and ``scot`` (Eq. 6), computed
from FFTs zero-padded to ``2L`` so the correlation is linear, not circular; and the
learnable ``phat_beta`` (``psi = |G_xy|^-beta`` with one exponent per frequency band:
``beta = 0`` is ``cc``, ``beta = 1`` is ``phat``), which gradient tuning fits.
"""
import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .framing import check_finite

EPS = 1e-12
SCOT_WIDTH = 4
# A peak ratio at least this means one clear peak: the confidence gate's default and
# where phat_or_<timing> trusts PHAT.
MIN_CONFIDENCE = 2.0


def max_itd(ear_distance_m: float, c: float = 343.0) -> float:
    """Largest ITD of the Woodworth model, ``D (pi/2 + 1) / (2c)``, in seconds."""
    if not ear_distance_m > 0:
        raise ValueError(f"ear distance must be positive, got {ear_distance_m}")
    return ear_distance_m * (math.pi / 2 + 1) / (2 * c)


def max_lag(ear_distance_m: float, sample_rate: float, c: float = 343.0) -> int:
    """The lag bound ``K = floor(tau_max * fs)`` in samples.

    >>> max_lag(0.18, 16000)
    10
    """
    return int(math.floor(max_itd(ear_distance_m, c) * sample_rate))


def _check_frames(frames: Tensor, max_lag: int) -> None:
    if frames.dim() < 2 or frames.size(-2) != 2:
        raise ValueError(f"expected frames shaped (..., 2, L), got {list(frames.shape)}")
    if max_lag < 0:
        raise ValueError(f"max_lag must be >= 0, got {max_lag}")
    if frames.size(-1) <= max_lag:
        raise ValueError(
            f"frame of {frames.size(-1)} samples is not longer than the lag range "
            f"K = {max_lag}: use longer frames")
    check_finite(frames, "frames")


def xcorr(frames: Tensor, max_lag: int) -> Tensor:
    """Time-domain linear cross-correlation of the two channels at lags ``-K..K``.

    Args:
        frames: ``(..., 2, L)``.
        max_lag: ``K``.

    Returns:
        ``(..., 2K + 1)``, index ``i`` is lag ``i - K``.

    Autograd and TorchScript.
    """
    _check_frames(frames, max_lag)
    return lagged_products(frames, max_lag)


def lagged_products(frames: Tensor, max_lag: int) -> Tensor:
    """:func:`xcorr` without the input checks, for callers that checked the frames.

    ``(..., 2, L) -> (..., 2K + 1)``; it has no data-dependent branch, so it also
    traces under ``torch.export``.
    """
    left = frames[..., 0, :]
    n = frames.size(-1)
    # Windows of the zero-padded right channel (a strided view) against the left:
    # row i is sum_n left[n] right[n + i - K], one batched matrix-vector product
    # instead of 2K + 1 separate products and sums (2x faster at L = 5440).
    windows = F.pad(frames[..., 1, :], (max_lag, max_lag)).unfold(-1, n, 1)
    return (windows @ left.unsqueeze(-1)).squeeze(-1)


def smooth_spectrum(power: Tensor, width: int = SCOT_WIDTH) -> Tensor:
    """Centred moving average over ``2 width + 1`` frequency bins.

    At the ends of the spectrum it is the mean of the bins that exist.

    Args:
        power: ``(..., bins)`` real.

    Returns:
        ``(..., bins)``.
    """
    if width == 0:
        return power
    bins = power.size(-1)
    # Shifted slices summed in place: faster than avg_pool1d on long spectra, and no
    # cumulative sum (whose differences would cancel across the spectrum's range).
    padded = F.pad(power, (width, width))
    total = padded[..., 0:bins].clone()
    for i in range(1, 2 * width + 1):
        total += padded[..., i:i + bins]
    k = torch.arange(bins, device=power.device)
    count = (k.clamp(max=width) + (bins - 1 - k).clamp(max=width) + 1).to(power.dtype)
    return total / count


def lag_basis(n_fft: int, max_lag: int, dtype: torch.dtype = torch.float32,
              band: Optional[Tensor] = None) -> Tensor:
    """Inverse real DFT evaluated only at lags ``-K..K``, as a matrix.

    ``c[j] = sum_k (a_k / n) (Re Y_k cos(2 pi k j / n) + Im Y_k sin(2 pi k j / n))``
    equals ``irfft(Y, n)[-j mod n]`` (``a_k = 1`` at DC and Nyquist, else 2): a matrix
    product with ``2K + 1`` columns is cheaper than the whole inverse FFT. ``band``
    ``(n_fft // 2 + 1,)`` (:func:`frequency_band`) multiplies each bin's rows, so every
    correlation taken through the basis sums only the bins of the band.

    Returns:
        ``(2, n_fft // 2 + 1, 2K + 1)``: the real-part and imaginary-part rows.
    """
    bins = n_fft // 2 + 1
    k = torch.arange(bins, dtype=torch.float64)[:, None]
    j = torch.arange(-max_lag, max_lag + 1, dtype=torch.float64)[None, :]
    a = torch.full((bins, 1), 2.0, dtype=torch.float64)
    a[0] = 1.0
    if n_fft % 2 == 0:
        a[-1] = 1.0
    if band is not None:
        a = a * band.to(torch.float64).reshape(bins, 1)
    phase = (2.0 * math.pi / n_fft) * k * j
    return torch.stack([a * torch.cos(phase), a * torch.sin(phase)]).div(n_fft).to(dtype)


def frequency_band(n_fft: int, sample_rate: float, min_freq_hz: float = 0.0,
                   max_freq_hz: float = 0.0) -> Tensor:
    """``(n_fft // 2 + 1,)`` float64: 1 at the bins whose frequency ``k fs / n`` lies in
    ``[min_freq_hz, max_freq_hz]`` (``max_freq_hz`` 0: the Nyquist frequency), 0 elsewhere.

    PHAT gives every bin the same weight, so where the talker leaves part of the band
    empty (speech above 8 kHz at 48 kHz, or a band the robot's own noise fills) that part
    adds only the noise's correlation; restricting the sum to the band is the usual
    remedy (HARK's and pyroomacoustics' frequency ranges).
    """
    nyquist = 0.5 * float(sample_rate)
    high = nyquist if max_freq_hz == 0.0 else float(max_freq_hz)
    if not (0.0 <= min_freq_hz < high <= nyquist):
        raise ValueError(f"the frequency band needs 0 <= min_freq_hz < max_freq_hz <= the "
                         f"Nyquist frequency {nyquist:g} Hz (max_freq_hz 0: Nyquist), got "
                         f"{min_freq_hz:g} and {max_freq_hz:g} Hz")
    # k fs / n in that order: exact in float64, so the Nyquist bin is at fs / 2 to the bit
    # (fs / n first puts it a rounding above, outside a band that ends there).
    f = torch.arange(n_fft // 2 + 1, dtype=torch.float64) * float(sample_rate) / n_fft
    band = ((f >= min_freq_hz) & (f <= high)).to(torch.float64)
    if not bool(band.any()):
        raise ValueError(f"the band {min_freq_hz:g}-{high:g} Hz holds no frequency bin of a "
                         f"{n_fft}-point FFT at {sample_rate:g} Hz: widen it")
    return band


def frame_spectra(frames: Tensor) -> Tensor:
    """Spectra of both channels zero-padded to ``2L``, as real and imaginary rows.

    ``(..., 2, L) -> (..., 2, 2, L + 1)``: channel, (real, imag), frequency bin.
    """
    spec = torch.fft.rfft(frames, n=2 * frames.size(-1))
    return torch.view_as_real(spec).transpose(-1, -2).contiguous()


def band_exponents(beta: Tensor, bins: int) -> Tensor:
    """Per-bin exponents of ``phat_beta`` from ``B`` equal-width bands over ``[0, fs/2]``.

    ``(B,) -> (bins,)``: bin ``k`` takes ``beta[floor(k B / bins)]``. Differentiable in
    ``beta``.
    """
    index = torch.div(torch.arange(bins, device=beta.device) * beta.numel(), bins,
                      rounding_mode="floor")
    return beta[index]


def gcc_from_spectra(spectra: Tensor, basis: Tensor, weighting: str = "phat",
                     scot_width: int = SCOT_WIDTH, eps: float = EPS,
                     beta: Optional[Tensor] = None) -> Tensor:
    """GCC at lags ``-K..K`` from :func:`frame_spectra` and :func:`lag_basis`.

    Args:
        spectra: ``(..., 2, 2, bins)``.
        basis: ``(2, bins, 2K + 1)``.
        beta: ``(B,)`` band exponents of ``phat_beta``.

    Returns:
        ``(..., 2K + 1)``.
    """
    ar = spectra[..., 0, 0, :]
    ai = spectra[..., 0, 1, :]
    br = spectra[..., 1, 0, :]
    bi = spectra[..., 1, 1, :]
    gr, gi = cross_spectrum(spectra)
    if weighting == "cc":
        pass
    elif weighting == "phat" or weighting == "scot":
        pa = torch.addcmul(ar * ar, ai, ai)
        pb = torch.addcmul(br * br, bi, bi)
        if weighting == "scot":
            pa = smooth_spectrum(pa, scot_width)
            pb = smooth_spectrum(pb, scot_width)
        # phat: |G| = |X_left| |X_right|
        inv = 1.0 / ((pa * pb).sqrt() + eps)
        gr = gr * inv
        gi = gi * inv
    elif weighting == "phat_beta":
        if beta is None:
            raise ValueError("phat_beta needs its band exponents beta")
        pa = torch.addcmul(ar * ar, ai, ai)
        pb = torch.addcmul(br * br, bi, bi)
        # |G|^-beta = exp(-beta log |G|), |G| = sqrt(pa pb)
        inv = torch.exp(-band_exponents(beta.to(gr.dtype), gr.size(-1))
                        * torch.log((pa * pb).sqrt() + eps))
        gr = gr * inv
        gi = gi * inv
    else:
        raise ValueError(f"unknown GCC weighting '{weighting}': expected cc, phat, scot or "
                         f"phat_beta")
    return lags_from_cross_spectrum(gr, gi, basis)


def cross_spectrum(spectra: Tensor) -> Tuple[Tensor, Tensor]:
    """``G_xy = X_left conj(X_right)`` of :func:`frame_spectra`, as its real and
    imaginary parts: ``(..., 2, 2, bins) -> (..., bins), (..., bins)``.

    Real arithmetic because complex kernels are slow on CPU.
    """
    ar = spectra[..., 0, 0, :]
    ai = spectra[..., 0, 1, :]
    br = spectra[..., 1, 0, :]
    bi = spectra[..., 1, 1, :]
    return torch.addcmul(ar * br, ai, bi), torch.addcmul(ai * br, ar, bi, value=-1.0)


def lags_from_cross_spectrum(gr: Tensor, gi: Tensor, basis: Tensor) -> Tensor:
    """The inverse FFT of a (weighted) cross-spectrum at lags ``-K..K``:
    ``(..., bins), (..., bins)`` and :func:`lag_basis` ``(2, bins, 2K + 1)`` ->
    ``(..., 2K + 1)``."""
    return gr @ basis[0] + gi @ basis[1]


def gcc(frames: Tensor, max_lag: int, weighting: str = "phat",
        scot_width: int = SCOT_WIDTH, eps: float = EPS, beta: Optional[Tensor] = None,
        band: Optional[Tensor] = None) -> Tensor:
    """Generalised cross-correlation (Eq. 2-6) at lags ``-K..K``.

    ``G_xy = X_left conj(X_right)`` from FFTs of length ``2L``; the correlation is
    the inverse FFT of ``psi G_xy`` with ``psi = 1`` (``cc``), ``1 / (|G_xy| + eps)``
    (``phat``) or ``1 / (sqrt(S|X|^2 S|Y|^2) + eps)`` (``scot``, ``S`` a moving average
    over ``2 scot_width + 1`` bins).

    Args:
        frames: ``(..., 2, L)``.
        max_lag: ``K``.
        weighting: ``cc``, ``phat``, ``scot`` or ``phat_beta`` (with ``beta (B,)``).
        band: ``(L + 1,)`` of :func:`frequency_band`: only its bins are summed (None: all).

    Returns:
        ``(..., 2K + 1)``, index ``i`` is lag ``i - K``.

    Autograd and TorchScript.
    """
    _check_frames(frames, max_lag)
    basis = lag_basis(2 * frames.size(-1), max_lag, frames.dtype, band).to(frames.device)
    return gcc_from_spectra(frame_spectra(frames), basis, weighting, scot_width, eps, beta)


def gcc_phat(frames: Tensor, max_lag: int) -> Tensor:
    """GCC with the phase transform, Eq. 5. ``(..., 2, L) -> (..., 2K + 1)``."""
    return gcc(frames, max_lag, "phat")


def gcc_scot(frames: Tensor, max_lag: int, scot_width: int = SCOT_WIDTH) -> Tensor:
    """GCC with the smoothed coherence transform, Eq. 6. ``(..., 2, L) -> (..., 2K + 1)``."""
    return gcc(frames, max_lag, "scot", scot_width)


def correlate(frames: Tensor, max_lag: int, method: str = "phat",
              scot_width: int = SCOT_WIDTH, beta: Optional[Tensor] = None) -> Tensor:
    """Correlation over lags by ``xcorr``, ``cc``, ``phat``, ``scot`` or ``phat_beta``
    (with its band exponents ``beta (B,)``).

    ``(..., 2, L) -> (..., 2K + 1)``.
    """
    if method == "xcorr":
        return xcorr(frames, max_lag)
    if method in ("cc", "phat", "scot", "phat_beta"):
        return gcc(frames, max_lag, method, scot_width, beta=beta)
    raise ValueError(f"unknown timing method '{method}': expected xcorr, cc, phat, scot or "
                     f"phat_beta")


def peak_lag(corr: Tensor) -> Tensor:
    """Lag of the correlation maximum, refined by a parabola through its neighbours.

    No refinement at the ends of the lag range or where the three points are not
    concave; a flat correlation (silence) gives lag 0.

    Args:
        corr: ``(..., 2K + 1)``, index ``i`` is lag ``i - K``.

    Returns:
        ``(...,)`` fractional lag in samples. Differentiable in ``corr`` (the
        refinement; the integer peak is piecewise constant).
    """
    n = corr.size(-1)
    k = (n - 1) // 2
    idx = corr.argmax(-1, keepdim=True)
    y0 = corr.gather(-1, (idx - 1).clamp(min=0))
    y1 = corr.gather(-1, idx)
    y2 = corr.gather(-1, (idx + 1).clamp(max=n - 1))
    denom = y0 - 2.0 * y1 + y2
    refine = (idx > 0) & (idx < n - 1) & (denom < 0)
    safe = torch.where(refine, denom, torch.full_like(denom, -1.0))
    delta = torch.where(refine, 0.5 * (y0 - y2) / safe, torch.zeros_like(denom))
    lag = (idx - k).to(corr.dtype) + delta
    flat = corr.amax(-1, keepdim=True) == corr.amin(-1, keepdim=True)
    return torch.where(flat, torch.zeros_like(lag), lag).squeeze(-1)


def peak_ratio(corr: Tensor, max_ratio: float = 100.0) -> Tensor:
    """Confidence of a correlation's peak: its height over its strongest rival.

    The rival is the highest other local maximum over the lags, or an end of the lag
    range where that is higher (an end bounds a peak beyond the range). ``1`` means
    two equal peaks (no telling which is the talker); the ratio is clamped to
    ``[1, max_ratio]``, ``max_ratio`` where no rival is above zero, and a
    correlation whose peak is not above zero (silence) gives 1.

    Args:
        corr: ``(..., 2K + 1)``, ``K >= 1``.

    Returns:
        ``(...,)`` ratio in ``[1, max_ratio]``.
    """
    n = corr.size(-1)
    lags = torch.arange(n, device=corr.device)
    left = torch.cat([corr[..., :1], corr[..., :-1]], -1)
    right = torch.cat([corr[..., 1:], corr[..., -1:]], -1)
    rival = ((corr > left) & (corr >= right)) | (lags == 0) | (lags == n - 1)
    main = corr.argmax(-1, keepdim=True)
    peak = corr.gather(-1, main).squeeze(-1)
    second = torch.where(rival & (lags != main), corr, torch.full_like(corr, -math.inf)).amax(-1)
    ratio = peak / torch.maximum(second, peak / max_ratio)
    return torch.where(peak > 0, ratio, torch.ones_like(ratio)).clamp(1.0, max_ratio)


def soft_peak_lag(corr: Tensor, temperature: float = 0.05) -> Tensor:
    """Differentiable peak lag: the mean lag under ``softmax(corr / (T max|corr|))``.

    Normalising by the frame's largest ``|corr|`` makes the temperature ``T`` mean the
    same for every method and level. ``T -> 0`` tends to the integer peak.

    Args:
        corr: ``(..., 2K + 1)``.

    Returns:
        ``(...,)`` lag in samples.
    """
    n = corr.size(-1)
    k = (n - 1) // 2
    scale = corr.abs().amax(-1, keepdim=True).clamp(min=1e-30)
    weights = torch.softmax(corr / (temperature * scale), -1)
    lags = torch.arange(-k, k + 1, dtype=corr.dtype, device=corr.device)
    return (weights * lags).sum(-1)


def itd(frames: Tensor, sample_rate: float, max_lag: int, method: str = "phat",
        scot_width: int = SCOT_WIDTH, beta: Optional[Tensor] = None) -> Tensor:
    """ITD in seconds of each frame: ``peak_lag(correlate(frames)) / fs``.

    Args:
        frames: ``(..., 2, L)``.

    Returns:
        ``(...,)`` seconds, ``> 0`` when the left ear hears the sound first.
    """
    return peak_lag(correlate(frames, max_lag, method, scot_width, beta)) / sample_rate
