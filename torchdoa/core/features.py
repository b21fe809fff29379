"""Per-frame features of the pipeline: the ITD and the selection ratio.

One function computes them for the offline pipeline, the parameter search and the
streaming module. Frames are processed in blocks that stay in cache, the two
channel spectra are computed once and serve both the GCC and, through their even
bins (the ``L``-point spectrum), the SRMR; the inverse FFT of the GCC is evaluated
only at the ``2K + 1`` lags it needs. The causal selectors (``srmr_causal`` and the
learned selector) also see the mono history window that ends with each frame.
"""
from typing import List, Optional, Tuple

import torch
from torch import Tensor

from ..functional.framing import check_finite
from ..functional.itd import SCOT_WIDTH, frame_spectra, gcc_from_spectra, lag_basis, lagged_products, peak_lag
from ..functional.voice import (
    band_ratio,
    frame_power,
    mono_mix,
    onset_ratio,
    power_onset_literal_ratio,
    srmr_band_energies,
    srmr_band_energies_from_spectrum,
    srmr_spectral_kernels,
)
from ..selectors.learned import raw_selector_features, selector_features, selector_probability

# Samples per channel in one block of frames: about 1e5 keeps a block's spectra and
# their element-wise temporaries in a core's L2 cache (measured: 0.1 s to 1.0 s frames
# were fastest between 0.5e5 and 2e5; 128 frames of 0.34 s ran 1.3x slower).
BLOCK_SAMPLES = 1 << 17


def block_frames(frame_length: int) -> int:
    """Frames per block for frames of ``frame_length`` samples, between 4 and 256."""
    return max(4, min(256, BLOCK_SAMPLES // max(frame_length, 1)))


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
                   scot_width: int = SCOT_WIDTH, history: Optional[Tensor] = None,
                   history_kernels: Optional[Tensor] = None,
                   beta: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """ITDs of several timing methods and scores of several voice methods of a block.

    The channel spectra are computed once for all GCC weightings and the SRMR. The
    score is the SRMR ratio for ``srmr`` (of the history window for ``srmr_causal``)
    and the frame power for ``po`` and ``learned`` (the onset ratio needs the previous
    frame: see :func:`finish_scores`); 0 for ``po_literal`` and ``silero`` (whose ratio
    the caller takes from :mod:`torchdoa.vad`).

    Args:
        frames: ``(..., frames, 2, L)``.
        history: ``(..., frames, W)`` mono windows ending with each frame
            (:func:`torchdoa.framing.history_frames`), for ``srmr_causal`` and
            ``learned``; ``history_kernels`` their :func:`srmr_spectral_kernels`.
        beta: ``(B,)`` band exponents for ``phat_beta``.

    Returns:
        ``(timings, ..., frames)`` ITD in seconds, ``(voices, ..., frames)`` scores and
        ``(..., frames, 13)`` raw features of the learned selector (empty without it).
    """
    length = frames.size(-1)
    # Only xcorr with po needs no spectrum; an empty tensor keeps TorchScript's types simple.
    needs_spectra = ("srmr" in voices or "learned" in voices
                     or any([t != "xcorr" for t in timings]))
    spectra = frame_spectra(frames) if needs_spectra else frames.new_empty(0)
    taus: List[Tensor] = []
    for timing in timings:
        if timing == "xcorr":
            corr = lagged_products(frames, max_lag)
        else:
            corr = gcc_from_spectra(spectra, basis, timing, scot_width, beta=beta)
        taus.append(peak_lag(corr) / sample_rate)
    history_energies = frames.new_empty(0)
    if "srmr_causal" in voices or "learned" in voices:  # HISTORY_VOICES
        if history is None or history_kernels is None:
            raise ValueError("srmr_causal and learned need the history windows")
        history_energies = srmr_band_energies(history, sample_rate, history_kernels)
    raw = frames.new_empty(0)
    scores: List[Tensor] = []
    for voice in voices:
        if voice == "srmr":
            # Even bins of the 2L-point spectra are the L-point spectrum.
            even = spectra[..., ::2][..., : length // 2 + 1]
            mono_even = 0.5 * (even[..., 0, :, :] + even[..., 1, :, :])
            mono_spec = torch.complex(mono_even[..., 0, :], mono_even[..., 1, :])
            mono = mono_mix(frames)
            scores.append(band_ratio(srmr_band_energies_from_spectrum(mono, mono_spec,
                                                                      srmr_kernels)))
        elif voice == "srmr_causal":
            scores.append(band_ratio(history_energies))
        elif voice == "po":
            scores.append(frame_power(frames))
        elif voice == "learned":
            power = frame_power(frames)
            raw = raw_selector_features(spectra, basis, history_energies, power,
                                        length / sample_rate)
            scores.append(power)
        elif voice == "po_literal" or voice == "silero":
            # po_literal needs the previous frame, silero the whole stream: the caller's.
            scores.append(torch.zeros_like(frames[..., 0, 0]))
        else:
            raise ValueError(f"unknown voice method '{voice}' for frame features: expected "
                             f"srmr, srmr_causal, po, po_literal, learned or silero")
    return _stack_rows(taus, frames), _stack_rows(scores, frames), raw


def _stack_rows(rows: List[Tensor], frames: Tensor) -> Tensor:
    """``rows`` of ``(..., frames)`` stacked, ``(0, ..., frames)`` when there are none
    (a caller may ask for timings and no voice, or the reverse)."""
    if len(rows) > 0:
        return torch.stack(rows)
    return frames.new_zeros([0] + list(frames.shape[:-2]))


def finish_scores(scores: Tensor, voices: List[str], frames: Tensor,
                  raw: Optional[Tensor] = None,
                  selector: Optional[List[Tensor]] = None) -> Tensor:
    """Turn block scores into ratios: onset ratios over the whole sequence of frames,
    and the learned selector's probability (which takes the onset among its features).

    ``scores``: ``(voices, ..., frames)``; ``frames``: ``(..., frames, 2, L)``;
    ``raw``: ``(..., frames, 13)``; ``selector``: the weights of
    :func:`torchdoa.selector.selector_probability`.
    """
    out: List[Tensor] = []
    for i, voice in enumerate(voices):
        if voice == "po":
            out.append(onset_ratio(scores[i]))
        elif voice == "po_literal":
            out.append(power_onset_literal_ratio(frames))
        elif voice == "learned":
            if raw is None or selector is None:
                raise ValueError("the learned selector needs its features and weights")
            out.append(learned_ratio(raw, onset_ratio(scores[i]), selector))
        else:
            out.append(scores[i])
    return _stack_rows(out, frames)


def learned_ratio(raw: Tensor, onset: Tensor, selector: List[Tensor]) -> Tensor:
    """The learned selector's probability, ``(..., frames, 13), (..., frames) -> (..., frames)``."""
    return selector_probability(selector_features(raw, onset), selector)


def multi_features(frames: Tensor, sample_rate: float, max_lag: int, timings: List[str],
                   voices: List[str], basis: Tensor, srmr_kernels: Tensor,
                   scot_width: int = SCOT_WIDTH, block: int = 0,
                   onsets: bool = True, history: Optional[Tensor] = None,
                   history_kernels: Optional[Tensor] = None, beta: Optional[Tensor] = None,
                   selector: Optional[List[Tensor]] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """:func:`frame_features` for several methods at once (the grid search's lattice).

    With ``onsets=False`` the ``po`` and ``learned`` rows hold the frame powers, for a
    caller that takes the onset ratio over a subsequence of the frames (and applies
    :func:`learned_ratio` to the raw features).

    Returns:
        ``(timings, ..., frames)`` ITD in seconds, ``(voices, ..., frames)`` ratios and
        ``(..., frames, 13)`` raw features of the learned selector (empty without it).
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
    if history_kernels is not None:
        history_kernels = history_kernels.to(device=frames.device, dtype=frames.dtype)
    if history is not None:
        history = history.to(frames.dtype)
    n = frames.size(-3)
    if block <= 0:
        block = block_frames(length)
    taus: List[Tensor] = []
    scores: List[Tensor] = []
    raws: List[Tensor] = []
    for start in range(0, max(n, 1), block):
        blk = frames[..., start:start + block, :, :].contiguous()
        hist = None if history is None else history[..., start:start + block, :].contiguous()
        tau, score, raw = block_features(blk, sample_rate, max_lag, timings, voices, basis,
                                         srmr_kernels, scot_width, hist, history_kernels, beta)
        taus.append(tau)
        scores.append(score)
        raws.append(raw)
    score = torch.cat(scores, -1)
    raw = torch.cat(raws, -2) if "learned" in voices else frames.new_empty(0)
    if onsets:
        score = finish_scores(score, voices, frames, raw, selector)
    return torch.cat(taus, -1), score, raw


def frame_features(frames: Tensor, sample_rate: float, max_lag: int, timing: str = "phat",
                   voice: str = "srmr", basis: Optional[Tensor] = None,
                   srmr_kernels: Optional[Tensor] = None, scot_width: int = SCOT_WIDTH,
                   block: int = 0, history: Optional[Tensor] = None,
                   history_kernels: Optional[Tensor] = None, beta: Optional[Tensor] = None,
                   selector: Optional[List[Tensor]] = None) -> Tuple[Tensor, Tensor]:
    """ITD and selection ratio of every frame of one framing.

    Args:
        frames: ``(..., frames, 2, L)`` consecutive frames (the power onsets compare
            neighbours along ``frames``).
        max_lag: ``K``.
        timing: ``xcorr``, ``cc``, ``phat``, ``scot`` or ``phat_beta`` (with ``beta``).
        voice: ``srmr``, ``srmr_causal``, ``po``, ``po_literal`` or ``learned``
            (``srmr_causal`` and ``learned`` with ``history (..., frames, W)`` and
            ``history_kernels``, ``learned`` with its ``selector`` weights).
        basis, srmr_kernels: from :func:`feature_kernels`, computed if None.
        block: frames per block, 0 for :func:`block_frames`.

    Returns:
        ``(..., frames)`` ITD in seconds and ``(..., frames)`` ratio.
    """
    length = frames.size(-1)
    if basis is None or srmr_kernels is None:
        basis, srmr_kernels = feature_kernels(length, sample_rate, max_lag, frames.dtype)
    tau, ratio, _ = multi_features(frames, sample_rate, max_lag, [timing], [voice], basis,
                                   srmr_kernels, scot_width, block, True, history,
                                   history_kernels, beta, selector)
    return tau[0], ratio[0]
