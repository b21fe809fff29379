"""Per-frame features of the pipeline: the ITD and the selection ratio.

One function computes them for the offline pipeline, the parameter search and the
streaming module. Frames are processed in blocks that stay in cache, the two
channel spectra are computed once and serve both the GCC and, through their even
bins (the ``L``-point spectrum), the SRMR; the inverse FFT of the GCC is evaluated
only at the ``2K + 1`` lags it needs.
"""
from typing import Optional, Tuple

import torch
from torch import Tensor

from .framing import check_finite
from .itd import SCOT_WIDTH, frame_spectra, gcc_from_spectra, lag_basis, peak_lag, xcorr
from .voice import (
    band_ratio,
    frame_power,
    mono_mix,
    onset_ratio,
    power_onset_literal_ratio,
    srmr_band_energies_from_spectrum,
    srmr_spectral_kernels,
)

BLOCK = 128


def feature_kernels(frame_length: int, sample_rate: float, max_lag: int,
                    dtype: torch.dtype = torch.float32) -> Tuple[Tensor, Tensor]:
    """The fixed matrices of a frame length: the GCC lag basis and the SRMR kernels.

    Returns:
        ``(2, L + 1, 2K + 1)`` and ``(n // 2 + 1, 8)``.
    """
    return (lag_basis(2 * frame_length, max_lag, dtype),
            srmr_spectral_kernels(frame_length, sample_rate, dtype))


def block_features(frames: Tensor, sample_rate: float, max_lag: int, timing: str,
                   voice: str, basis: Tensor, srmr_kernels: Tensor,
                   scot_width: int = SCOT_WIDTH) -> Tuple[Tensor, Tensor]:
    """ITD and per-frame voice score of a block of frames.

    The score is the SRMR ratio for ``srmr`` and the frame power for ``po`` (the
    onset ratio needs the previous frame: see :func:`frame_features`); for
    ``po_literal`` it is 0 here.

    Args:
        frames: ``(..., frames, 2, L)``.

    Returns:
        ``(..., frames)`` ITD in seconds and ``(..., frames)`` score.
    """
    length = frames.size(-1)
    spectra: Optional[Tensor] = None
    if timing == "xcorr":
        corr = xcorr(frames, max_lag)
    else:
        spectra = frame_spectra(frames)
        corr = gcc_from_spectra(spectra, basis, timing, scot_width)
    tau = peak_lag(corr) / sample_rate
    if voice == "srmr":
        if spectra is None:
            mono_spec = torch.fft.rfft(mono_mix(frames))
        else:
            # Even bins of the 2L-point spectra are the L-point spectrum.
            even = spectra[..., ::2][..., : length // 2 + 1]
            mono = 0.5 * (even[..., 0, :, :] + even[..., 1, :, :])
            mono_spec = torch.complex(mono[..., 0, :], mono[..., 1, :])
        score = band_ratio(srmr_band_energies_from_spectrum(mono_spec, length, srmr_kernels))
    elif voice == "po":
        score = frame_power(frames)
    elif voice == "po_literal":
        score = torch.zeros_like(tau)
    else:
        raise ValueError(f"unknown voice method '{voice}': expected srmr, po or po_literal")
    return tau, score


def frame_features(frames: Tensor, sample_rate: float, max_lag: int, timing: str = "phat",
                   voice: str = "srmr", basis: Optional[Tensor] = None,
                   srmr_kernels: Optional[Tensor] = None, scot_width: int = SCOT_WIDTH,
                   block: int = BLOCK) -> Tuple[Tensor, Tensor]:
    """ITD and selection ratio of every frame of one framing.

    Args:
        frames: ``(..., frames, 2, L)`` consecutive frames (the power onsets compare
            neighbours along ``frames``).
        max_lag: ``K``.
        timing: ``xcorr``, ``cc``, ``phat`` or ``scot``.
        voice: ``srmr``, ``po`` or ``po_literal``.
        basis, srmr_kernels: from :func:`feature_kernels`, computed if None.
        block: frames per block.

    Returns:
        ``(..., frames)`` ITD in seconds and ``(..., frames)`` ratio.
    """
    if frames.dim() < 3 or frames.size(-2) != 2:
        raise ValueError(f"expected frames shaped (..., frames, 2, L), got {list(frames.shape)}")
    length = frames.size(-1)
    if length <= max_lag:
        raise ValueError(f"frame of {length} samples is not longer than the lag range "
                         f"K = {max_lag}: use longer frames")
    check_finite(frames, "frames")
    if basis is None or srmr_kernels is None:
        basis, srmr_kernels = feature_kernels(length, sample_rate, max_lag, frames.dtype)
    basis = basis.to(device=frames.device, dtype=frames.dtype)
    srmr_kernels = srmr_kernels.to(device=frames.device, dtype=frames.dtype)
    n = frames.size(-3)
    taus = []
    scores = []
    for start in range(0, max(n, 1), block):
        blk = frames[..., start:start + block, :, :].contiguous()
        tau, score = block_features(blk, sample_rate, max_lag, timing, voice, basis,
                                    srmr_kernels, scot_width)
        taus.append(tau)
        scores.append(score)
    tau = torch.cat(taus, -1)
    score = torch.cat(scores, -1)
    if voice == "po":
        score = onset_ratio(score)
    elif voice == "po_literal":
        score = power_onset_literal_ratio(frames)
    return tau, score
