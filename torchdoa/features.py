"""Per-frame features of the pipeline: the ITD and the selection ratio.

One function computes them for the offline pipeline, the parameter search and the
streaming module. Frames are processed in blocks that stay in cache, the two
channel spectra are computed once and serve both the GCC and, through their even
bins (the ``L``-point spectrum), the SRMR; the inverse FFT of the GCC is evaluated
only at the ``2K + 1`` lags it needs.
"""
from typing import List, Optional, Tuple

import torch
from torch import Tensor

from .framing import check_finite
from .itd import SCOT_WIDTH, frame_spectra, gcc_from_spectra, lag_basis, lagged_products, peak_lag
from .voice import (
    band_ratio,
    frame_power,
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


def block_features(frames: Tensor, sample_rate: float, max_lag: int, timings: List[str],
                   voices: List[str], basis: Tensor, srmr_kernels: Tensor,
                   scot_width: int = SCOT_WIDTH) -> Tuple[Tensor, Tensor]:
    """ITDs of several timing methods and scores of several voice methods of a block.

    The channel spectra are computed once for all GCC weightings and the SRMR. The
    score is the SRMR ratio for ``srmr`` and the frame power for ``po`` (the onset
    ratio needs the previous frame: see :func:`frame_features`); 0 for ``po_literal``.

    Args:
        frames: ``(..., frames, 2, L)``.

    Returns:
        ``(timings, ..., frames)`` ITD in seconds and ``(voices, ..., frames)`` scores.
    """
    length = frames.size(-1)
    # Only xcorr with po needs no spectrum; an empty tensor keeps TorchScript's types simple.
    needs_spectra = "srmr" in voices or any([t != "xcorr" for t in timings])
    spectra = frame_spectra(frames) if needs_spectra else frames.new_empty(0)
    taus: List[Tensor] = []
    for timing in timings:
        if timing == "xcorr":
            corr = lagged_products(frames, max_lag)
        else:
            corr = gcc_from_spectra(spectra, basis, timing, scot_width)
        taus.append(peak_lag(corr) / sample_rate)
    scores: List[Tensor] = []
    for voice in voices:
        if voice == "srmr":
            # Even bins of the 2L-point spectra are the L-point spectrum.
            even = spectra[..., ::2][..., : length // 2 + 1]
            mono = 0.5 * (even[..., 0, :, :] + even[..., 1, :, :])
            mono_spec = torch.complex(mono[..., 0, :], mono[..., 1, :])
            scores.append(band_ratio(srmr_band_energies_from_spectrum(mono_spec, length,
                                                                      srmr_kernels)))
        elif voice == "po":
            scores.append(frame_power(frames))
        elif voice == "po_literal":
            scores.append(torch.zeros_like(frames[..., 0, 0]))
        else:
            raise ValueError(f"unknown voice method '{voice}': expected srmr, po or po_literal")
    return torch.stack(taus), torch.stack(scores)


def finish_scores(scores: Tensor, voices: List[str], frames: Tensor) -> Tensor:
    """Turn block scores into ratios: onset ratios over the whole sequence of frames.

    ``scores``: ``(voices, ..., frames)``; ``frames``: ``(..., frames, 2, L)``.
    """
    out: List[Tensor] = []
    for i, voice in enumerate(voices):
        if voice == "po":
            out.append(onset_ratio(scores[i]))
        elif voice == "po_literal":
            out.append(power_onset_literal_ratio(frames))
        else:
            out.append(scores[i])
    return torch.stack(out)


def multi_features(frames: Tensor, sample_rate: float, max_lag: int, timings: List[str],
                   voices: List[str], basis: Tensor, srmr_kernels: Tensor,
                   scot_width: int = SCOT_WIDTH, block: int = BLOCK,
                   onsets: bool = True) -> Tuple[Tensor, Tensor]:
    """:func:`frame_features` for several methods at once (the grid search's lattice).

    With ``onsets=False`` the ``po`` rows hold the frame powers, for a caller that
    takes the onset ratio over a subsequence of the frames.

    Returns:
        ``(timings, ..., frames)`` ITD in seconds and ``(voices, ..., frames)`` ratios.
    """
    if frames.dim() < 3 or frames.size(-2) != 2:
        raise ValueError(f"expected frames shaped (..., frames, 2, L), got {list(frames.shape)}")
    length = frames.size(-1)
    if length <= max_lag:
        raise ValueError(f"frame of {length} samples is not longer than the lag range "
                         f"K = {max_lag}: use longer frames")
    check_finite(frames, "frames")
    basis = basis.to(device=frames.device, dtype=frames.dtype)
    srmr_kernels = srmr_kernels.to(device=frames.device, dtype=frames.dtype)
    n = frames.size(-3)
    taus: List[Tensor] = []
    scores: List[Tensor] = []
    for start in range(0, max(n, 1), block):
        blk = frames[..., start:start + block, :, :].contiguous()
        tau, score = block_features(blk, sample_rate, max_lag, timings, voices, basis,
                                    srmr_kernels, scot_width)
        taus.append(tau)
        scores.append(score)
    score = torch.cat(scores, -1)
    if onsets:
        score = finish_scores(score, voices, frames)
    return torch.cat(taus, -1), score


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
    length = frames.size(-1)
    if basis is None or srmr_kernels is None:
        basis, srmr_kernels = feature_kernels(length, sample_rate, max_lag, frames.dtype)
    tau, ratio = multi_features(frames, sample_rate, max_lag, [timing], [voice], basis,
                                srmr_kernels, scot_width, block)
    return tau[0], ratio[0]
