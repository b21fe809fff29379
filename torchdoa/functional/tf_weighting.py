"""A time-frequency weighting of GCC-PHAT, per frequency band, from what a frame and
the causal noise estimate before it say about each band.

GCC-PHAT gives every bin the same say. Where the robot's fan or servos dominate a
band, that band's phase points at the noise; :func:`band_weighted_phat` multiplies
each bin's phase-transformed cross-spectrum by a weight in ``[0, 1]`` of its band:

``c_j = sum_k w_(b(k)) Re(G_k exp(-i w_k j)) / |G_k|`` (up to the inverse DFT's bin weights),

``b(k) = floor(k B / bins)`` the band of bin ``k`` (``B`` equal-width bands over
``[0, fs/2]``, as ``phat_beta``'s). With ``w = 1`` it is plain PHAT. The weight comes
from a network (:mod:`torchdoa.weightings.learned_phat`) reading
:func:`band_features`: per band, the frame's and the noise's level, their ratio (the
a-posteriori SNR), the frame's and the noise's inter-channel coherence and level
difference, how well the frame's cross-spectrum phase agrees with the noise's (a band
the noise dominates has the noise's phase), and where the band is. The band sums are
taken over linear quantities first and the ratios after, so a band's coherence is the
coherence of its averaged spectra (``<= 1`` by Cauchy-Schwarz), not a mean of ones.

Because ``w`` is constant within a band, ``c = sum_b w_b M_b`` with the band partial
correlations ``M_b`` of :func:`band_partials`: training steps the weights against
``(frames, B, 2K + 1)`` partials computed once, instead of the whole spectra.

All of it is element-wise work per bin and one index-add into bands: TorchScript-able,
``torch.export``-able and differentiable in the spectra, the noise and the weights.
"""
from typing import Optional, Tuple

import torch
from torch import Tensor

from .itd import EPS, cross_spectrum, lags_from_cross_spectrum
from .noise import POWER_EPS, snr_gain, spectral_entries

BANDS = 256
FEATURES = ("log_snr", "log_level", "log_noise_level", "coherence", "noise_coherence",
            "noise_phase_agreement", "level_difference", "noise_level_difference", "frequency")


def band_index(bins: int, bands: int, device: torch.device = torch.device("cpu")) -> Tensor:
    """``(bins,)`` int64: the band ``floor(k B / bins)`` of every bin ``k``."""
    if bins < 1 or bands < 1:
        raise ValueError(f"need at least one bin and one band, got {bins} and {bands}")
    return torch.div(torch.arange(bins, device=device) * bands, bins, rounding_mode="floor")


def band_sums(values: Tensor, index: Tensor, bands: int) -> Tensor:
    """``(..., bins)`` -> ``(..., bands)``: each band's sum of its bins' values."""
    shape = list(values.shape[:-1]) + [bands]
    return torch.zeros(shape, dtype=values.dtype, device=values.device).index_add(-1, index, values)


def band_features(spectra: Tensor, noise: Tensor, index: Tensor, bands: int,
                  eps: float = POWER_EPS, log_snr_min: float = -10.0,
                  log_snr_max: float = 15.0) -> Tensor:
    """Each band's features (:data:`FEATURES`, module docstring).

    Args:
        spectra: ``(..., 2, 2, bins)`` of :func:`~torchdoa.functional.itd.frame_spectra`.
        noise: ``(..., 4 bins)`` ``(N_ll, N_rr, Re N_lr, Im N_lr)`` before the frame
            (:func:`~torchdoa.functional.noise.track_noise`; zeros: no noise frame yet).
        index: ``(bins,)`` of :func:`band_index`; bands: ``B``.

    Returns:
        ``(..., B, 9)``. Logs are natural; the SNR's is clamped to ``[-10, 15]`` (no
        noise frame yet reads as a clean band); a band without bins is all zeros.
    """
    bins = spectra.size(-1)
    # (..., 8, bins): the frame's |X_l|^2, |X_r|^2, Re G, Im G, then the noise's.
    linear = torch.cat([spectral_entries(spectra), noise], -1)
    shape = list(linear.shape[:-1]) + [8, bins]
    m = band_sums(linear.reshape(shape), index, bands)
    pl, pr, gr, gi = m[..., 0, :], m[..., 1, :], m[..., 2, :], m[..., 3, :]
    nl, nr, hr, hi = m[..., 4, :], m[..., 5, :], m[..., 6, :], m[..., 7, :]
    power = 0.5 * (pl + pr)
    noise_power = 0.5 * (nl + nr)
    log_power = torch.log(power + eps)
    log_noise = torch.log(noise_power + eps)
    g2 = torch.addcmul(gr * gr, gi, gi)
    h2 = torch.addcmul(hr * hr, hi, hi)
    frequency = (torch.arange(bands, dtype=spectra.dtype, device=spectra.device) + 0.5) / bands
    return torch.stack([
        (log_power - log_noise).clamp(log_snr_min, log_snr_max),
        log_power - log_power.mean(-1, keepdim=True),
        log_noise - log_noise.mean(-1, keepdim=True),
        g2 / (pl * pr + eps),
        h2 / (nl * nr + eps),
        torch.addcmul(gr * hr, gi, hi) / (torch.sqrt(g2 * h2) + eps),
        torch.log(pl + eps) - torch.log(pr + eps),
        torch.log(nl + eps) - torch.log(nr + eps),
        frequency.expand(log_power.shape),
    ], -1)


def phat_cross_spectrum(spectra: Tensor, eps: float = EPS) -> Tuple[Tensor, Tensor]:
    """``G / |G|``: ``(..., 2, 2, bins)`` -> real and imaginary ``(..., bins)``, the
    cross-spectrum PHAT correlates (``|G| = |X_l| |X_r|``, as
    :func:`~torchdoa.functional.itd.gcc_from_spectra`)."""
    gr, gi = cross_spectrum(spectra)
    ar, ai = spectra[..., 0, 0, :], spectra[..., 0, 1, :]
    br, bi = spectra[..., 1, 0, :], spectra[..., 1, 1, :]
    inv = 1.0 / ((torch.addcmul(ar * ar, ai, ai) * torch.addcmul(br * br, bi, bi)).sqrt() + eps)
    return gr * inv, gi * inv


def floored_weights(weights: Tensor, floor: float, inverse_snr: Optional[Tensor] = None,
                    oversubtraction: float = 0.0) -> Tensor:
    """``(..., B)`` -> ``(..., B)``: ``f + (1 - f) w``, every band lifted toward PHAT's 1
    (``floor`` 0: the weights as they are; 1: plain PHAT).

    ``f`` is ``floor`` in every band, or, given the bands' ``(..., B)`` inverse
    a-posteriori SNRs ``N / P`` against the noise estimate and an ``oversubtraction``
    ``beta > 0``, ``floor`` times ``snr_weighted_phat``'s gain ``max(1 - beta N / P, 0)``
    (:func:`~torchdoa.functional.noise.snr_gain`): a band a steady noise explains (a fan)
    gets no floor, so the floor lets back only bands where the frame stands above its
    noise. ``beta`` of a few, as there: a band of noise alone still reads ``P / N`` a few
    tenths above 1 by chance, and the many such bands would otherwise outvote the talker's."""
    if inverse_snr is None or oversubtraction <= 0.0:
        return floor + (1.0 - floor) * weights
    f = floor * snr_gain(inverse_snr, inverse_snr.new_full((), oversubtraction),
                         inverse_snr.new_zeros(()))
    return f + (1.0 - f) * weights


def band_inverse_snr(features: Tensor) -> Tensor:
    """``(..., B, F)`` :func:`band_features` -> ``(..., B)`` ``N / P`` of each band (from
    its clamped log SNR, so a band before any noise frame reads as clean)."""
    return torch.exp(-features[..., 0])


def band_weighted_phat(spectra: Tensor, weights: Tensor, index: Tensor, basis: Tensor,
                       eps: float = EPS) -> Tensor:
    """GCC-PHAT with each bin weighted by its band's weight (module docstring).

    Args:
        spectra: ``(..., 2, 2, bins)``; weights: ``(..., B)``; index: ``(bins,)`` of
            :func:`band_index`; basis: ``(2, bins, 2K + 1)`` of
            :func:`~torchdoa.functional.itd.lag_basis`.

    Returns:
        ``(..., 2K + 1)``.
    """
    pr, pi = phat_cross_spectrum(spectra, eps)
    w = weights.index_select(-1, index)
    return lags_from_cross_spectrum(pr * w, pi * w, basis)


def band_partials(spectra: Tensor, index: Tensor, bands: int, basis: Tensor,
                  eps: float = EPS) -> Tensor:
    """Each band's share of the PHAT correlation: ``(..., 2, 2, bins)`` ->
    ``(..., B, 2K + 1)``, so that ``(weights.unsqueeze(-2) @ partials).squeeze(-2)``
    is :func:`band_weighted_phat` (and their sum over bands plain PHAT)."""
    pr, pi = phat_cross_spectrum(spectra, eps)
    per_bin = pr.unsqueeze(-1) * basis[0] + pi.unsqueeze(-1) * basis[1]  # (..., bins, 2K + 1)
    shape = list(per_bin.shape[:-2]) + [bands, per_bin.size(-1)]
    return torch.zeros(shape, dtype=per_bin.dtype, device=per_bin.device).index_add(-2, index, per_bin)
