"""A causal estimate of the noise between a talker's words, and GCC weighted by it.

The noise estimate is the 2x2 spectral matrix per frequency bin,
``N = [[N_ll, N_lr], [conj(N_lr), N_rr]]``, averaged over the frames that count as
noise. A frame counts as noise when its power is within a factor ``margin`` of the
lowest frame power of the last ``W`` frames, itself included (minimum statistics,
Martin 2001): speech and motor bursts rise above that floor while the fan and the
room stay on it, so no speech label is needed. The average decays by ``a`` per noise
frame and is divided by the equally decayed count of the frames in it, so a young
estimate is not biased towards zero. Frame ``t`` is weighted by the estimate of the
frames before it: the state carried after each frame is all a stream keeps.

Three weightings of the cross-spectrum use it (``../shared/METHOD.md`` conventions:
``G = X_left conj(X_right)``, lags ``-K..K``):

- :func:`noise_subtracted_phat`: PHAT of ``G - N_lr``;
- :func:`snr_weighted_phat`: PHAT times a Wiener-like gain
  ``max(1 - beta / gamma, floor)`` of the a-posteriori SNR
  ``gamma = (|X_l|^2 + |X_r|^2) / (N_ll + N_rr)``;
- :func:`whitened_gcc`: the matched filter of a source in the known noise,
  ``|a^H N^-1 x|^2 / a^H N^-1 a`` for the steering vector ``a(j) = [1, exp(-i w j)]``
  (the statistic that GEVD-MUSIC approximates), summed over bins: a bin of noise
  alone weighs about 1 and a bin where the talker rises above the noise its SNR.
  With white noise (``N = s^2 I``) its lag-dependent part is
  ``Re(G exp(-i w j)) / s^2``, GCC weighted by the inverse noise power.

The state of a stream, ``(..., 4 bins + 1 + W - 1)``: the decayed sums of the noise
frames' ``(|X_l|^2, |X_r|^2, Re G, Im G)`` per bin, their decayed count, and
``1 / (p + eps)`` of the last ``W - 1`` frame powers ``p`` (zeros, the state of a new
stream, are no frames: its first frame is its own floor and counts as noise).

All of it is batched matrix algebra over consecutive frames, with no loop over frames
(so ``torch.export`` keeps the frame count free), TorchScript-able and differentiable
in the decay, the floor and the loading.
"""
from typing import Tuple

import torch
from torch import Tensor

from .itd import EPS, SCOT_WIDTH, cross_spectrum, lags_from_cross_spectrum, smooth_spectrum

POWER_EPS = 1e-20


def noise_state_width(bins: int, window: int) -> int:
    """``4 bins + 1 + window - 1``: the carried sums, their count and past powers."""
    return 4 * bins + window


def spectral_entries(spectra: Tensor) -> Tensor:
    """``(..., 2, 2, bins)`` spectra -> ``(..., 4 bins)``: ``|X_l|^2, |X_r|^2, Re G,
    Im G`` of every bin, the entries of the frame's 2x2 spectral matrix."""
    ar = spectra[..., 0, 0, :]
    ai = spectra[..., 0, 1, :]
    br = spectra[..., 1, 0, :]
    bi = spectra[..., 1, 1, :]
    gr, gi = cross_spectrum(spectra)
    return torch.cat([torch.addcmul(ar * ar, ai, ai), torch.addcmul(br * br, bi, bi), gr, gi], -1)


def noise_frames(power: Tensor, inverse_history: Tensor, margin: float, window: int,
                 eps: float = POWER_EPS) -> Tuple[Tensor, Tensor]:
    """Which frames count as noise, by minimum statistics.

    Args:
        power: ``(..., frames)`` mean power of consecutive frames.
        inverse_history: ``(..., W - 1)`` ``1 / (p + eps)`` of the frames before them
            (zeros: no frame).
        margin: ``>= 1``, how far above the window's lowest power a noise frame may be.
        window: ``W``, the frames of the window.

    Returns:
        ``(..., frames)`` 1.0 for a noise frame, else 0.0, and ``(..., frames, W - 1)``
        the inverse history carried after each frame.
    """
    inverse = 1.0 / (power + eps)
    seq = torch.cat([inverse_history, inverse], -1)
    windows = seq.unfold(-1, window, 1)
    floor = windows.amax(-1)
    noise = ((power + eps) * floor <= margin).to(power.dtype)
    return noise, windows[..., 1:]


def decayed_sums(values: Tensor, weights: Tensor, decay: Tensor, state: Tensor) -> Tensor:
    """``S_t = c_t S_(t-1) + (1 - c_t) v_t`` with ``c_t = 1 - (1 - decay) w_t``, for
    every frame ``t`` of a sequence, continuing from ``S_(-1) = state``.

    Args:
        values: ``(..., frames, V)``; weights: ``(..., frames)`` in ``[0, 1]``;
        decay: scalar tensor in ``(0, 1)``; state: ``(..., V)``.

    Returns:
        ``(..., frames, V)``, the sums after each frame, as one matrix product:
        ``S_t = P_(0..t) S_(-1) + sum_(s <= t) (1 - c_s) P_(s+1..t) v_s`` where
        ``P_(s..t)`` is the product of ``c`` over ``s..t``, from cumulative logs.
    """
    keep = 1.0 - (1.0 - decay) * weights
    cum = torch.cumsum(torch.log(keep), -1)
    n = weights.size(-1)
    t = torch.arange(n, device=weights.device)
    later = (t.unsqueeze(-1) >= t.unsqueeze(0))
    gap = cum.unsqueeze(-1) - cum.unsqueeze(-2)
    # gap > 0 only above the diagonal, which the mask drops: clamping keeps exp finite.
    mix = torch.where(later, torch.exp(gap.clamp(max=0.0)), torch.zeros_like(gap))
    mix = mix * (1.0 - keep).unsqueeze(-2)
    return mix @ values + torch.exp(cum).unsqueeze(-1) * state.unsqueeze(-2)


def track_noise(frames: Tensor, spectra: Tensor, state: Tensor, decay: Tensor,
                margin: float, bins: int, window: int, eps: float = POWER_EPS
                ) -> Tuple[Tensor, Tensor]:
    """The noise estimate before each frame, and the state after each.

    Args:
        frames: ``(..., frames, 2, L)``; spectra: ``(..., frames, 2, 2, bins)``.
        state: ``(..., 4 bins + W)`` (:func:`noise_state_width`).
        decay: per noise frame, scalar tensor in ``(0, 1)``.
        bins, window: ``L + 1``, the spectra's bins, and ``W``, as the caller's
            constants: the state is split by them, so ``torch.export`` sees its fixed
            layout.

    Returns:
        ``(..., frames, 4 bins)`` the estimate ``(N_ll, N_rr, Re N_lr, Im N_lr)`` from
        the frames before each frame (zeros before the first noise frame), and the
        ``(..., frames, 4 bins + W)`` state carried after each frame.
    """
    entries = spectral_entries(spectra)
    width = 4 * bins + 1
    sums_before = state.narrow(-1, 0, width)
    noise, history = noise_frames(frames.pow(2).mean((-1, -2)),
                                  state.narrow(-1, width, window - 1), margin, window)
    values = torch.cat([entries, torch.ones_like(entries[..., :1])], -1)
    sums = decayed_sums(values, noise, decay, sums_before)
    before = torch.cat([sums_before.unsqueeze(-2), sums[..., :-1, :]], -2)
    count = before.narrow(-1, 4 * bins, 1)
    estimate = before.narrow(-1, 0, 4 * bins) / count.clamp(min=eps)
    return estimate, torch.cat([sums, history], -1)


def noise_subtracted_phat(spectra: Tensor, noise: Tensor, basis: Tensor,
                          eps: float = EPS) -> Tensor:
    """PHAT of ``G - N_lr``: ``(..., 2, 2, bins)``, ``(..., 4 bins)`` -> ``(..., 2K + 1)``."""
    bins = spectra.size(-1)
    gr, gi = cross_spectrum(spectra)
    gr = gr - noise[..., 2 * bins:3 * bins]
    gi = gi - noise[..., 3 * bins:]
    inv = 1.0 / (torch.hypot(gr, gi) + eps)
    return lags_from_cross_spectrum(gr * inv, gi * inv, basis)


def snr_gain(inverse_snr: Tensor, oversubtraction: Tensor, floor: Tensor) -> Tensor:
    """``max(1 - beta / gamma, floor)`` of the a-posteriori SNRs ``gamma``, given as
    ``1 / gamma = N / P`` (any shape): :func:`snr_weighted_phat`'s gain per bin, and the
    scale of ``learned_phat``'s floor per band
    (:func:`~torchdoa.functional.tf_weighting.floored_weights`)."""
    return torch.maximum(1.0 - oversubtraction * inverse_snr, floor)


def snr_weighted_phat(spectra: Tensor, noise: Tensor, basis: Tensor, floor: Tensor,
                      oversubtraction: Tensor, width: int = SCOT_WIDTH,
                      eps: float = EPS) -> Tensor:
    """PHAT times ``max(1 - beta / gamma, floor)``, ``gamma`` the a-posteriori SNR of
    the bin and ``beta`` the over-subtraction: ``(..., 2, 2, bins)``, ``(..., 4 bins)``
    -> ``(..., 2K + 1)``.

    ``beta = 1`` is the Wiener gain of the a-posteriori SNR. A bin of noise alone has
    ``gamma`` about exponentially distributed, above 2 in one bin of seven, and there
    are many more such bins than bins a talker dominates: ``beta`` of a few keeps their
    summed weight from outvoting the talker. Both powers are smoothed across
    ``2 width + 1`` bins first, as SCOT's spectra: a frame's periodogram and a noise
    estimate from a few frames vary by tens of percent per bin, and their chance
    ratios would pass as high SNR."""
    bins = spectra.size(-1)
    entries = spectral_entries(spectra)
    power = smooth_spectrum(entries[..., :bins] + entries[..., bins:2 * bins], width)
    noise_power = smooth_spectrum(noise[..., :bins] + noise[..., bins:2 * bins], width)
    gain = snr_gain(noise_power / (power + eps), oversubtraction, floor)
    gr, gi = entries[..., 2 * bins:3 * bins], entries[..., 3 * bins:]
    inv = gain / (torch.hypot(gr, gi) + eps)
    return lags_from_cross_spectrum(gr * inv, gi * inv, basis)


def whitened_gcc(spectra: Tensor, noise: Tensor, basis: Tensor, loading: Tensor,
                 eps: float = EPS) -> Tensor:
    """The whitened matched filter over lags (module docstring).

    Each bin's term is ``|a^H N^-1 x|^2 / a^H N^-1 a``: the frame's power in the
    direction ``a`` after whitening by the noise, about 1 where the bin holds noise
    alone and its SNR where a source rises above the noise. ``N`` is loaded by
    ``loading > 0`` times the frame's own power ``(|X_l|^2 + |X_r|^2) / 2``: that caps a
    bin's weight at about ``2 / loading``, and before any noise frame (``N = 0``) the
    term is ``|a^H x|^2 / (loading |x|^2 / 2)``, a PHAT-like equal weight per bin.

    Args:
        spectra: ``(..., 2, 2, bins)``; noise: ``(..., 4 bins)``; basis: ``(2, bins,
        2K + 1)`` of :func:`~torchdoa.functional.itd.lag_basis`.

    Returns:
        ``(..., 2K + 1)``, the bins' terms weighted as the inverse DFT's.
    """
    bins = spectra.size(-1)
    k = (basis.size(-1) - 1) // 2
    weight = basis[0, :, k]
    # A bin outside the basis's frequency band has weight 0 and no term.
    unit = torch.where(weight != 0.0, weight, torch.ones_like(weight)).unsqueeze(-1)
    cos = basis[0] / unit
    sin = basis[1] / unit
    ar = spectra[..., 0, 0, :]
    ai = spectra[..., 0, 1, :]
    br = spectra[..., 1, 0, :]
    bi = spectra[..., 1, 1, :]
    p = noise[..., 2 * bins:3 * bins]
    q = noise[..., 3 * bins:]
    load = loading * 0.5 * (torch.addcmul(ar * ar, ai, ai) + torch.addcmul(br * br, bi, bi)) + eps
    n11 = noise[..., :bins] + load
    n22 = noise[..., bins:2 * bins] + load
    det = n11 * n22 - (p * p + q * q)
    # y = adj(N) x = det N^-1 x; the det's powers are divided out below.
    y1r = n22 * ar - (p * br - q * bi)
    y1i = n22 * ai - (p * bi + q * br)
    y2r = n11 * br - (p * ar + q * ai)
    y2i = n11 * bi - (p * ai - q * ar)
    hr = y1r * y2r + y1i * y2i
    hi = y1i * y2r - y1r * y2i
    power = y1r * y1r + y1i * y1i + y2r * y2r + y2i * y2i
    # |a^H adj(N) x|^2 and a^H adj(N) a over the lags, a(j) = [1, exp(-i w j)].
    num = power.unsqueeze(-1) + 2.0 * (hr.unsqueeze(-1) * cos + hi.unsqueeze(-1) * sin)
    den = (n11 + n22).unsqueeze(-1) - 2.0 * (p.unsqueeze(-1) * cos + q.unsqueeze(-1) * sin)
    term = num / (den * det.unsqueeze(-1) + eps)
    return (term * weight.unsqueeze(-1)).sum(-2)
