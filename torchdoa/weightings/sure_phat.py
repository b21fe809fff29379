"""PHAT where PHAT is sure, another timing elsewhere: ``phat_or_<timing>``; PHAT where
it agrees with the other timing: ``agree_phat_<timing>``.

Per frame, the correlation is plain GCC-PHAT's when PHAT's peak ratio
(:func:`~torchdoa.functional.itd.peak_ratio`) exceeds ``min_confidence`` (the same
option and meaning as the confidence gate: one clear peak), and the base timing's
(e.g. ``learned_phat``, ``whitened_gcc``) otherwise. Why: held out on kemar-dev the
noise-aware and learned timings fix the frames a louder noise takes from PHAT, but
they broaden the peak where PHAT was already right (quiet recordings lose 1-4 deg of
MAE), and behind the confidence gate PHAT's sure frames are its accurate ones. The
base runs on every frame, so its state (the causal noise estimate) is the same as
when it runs alone and offline equals streaming frame by frame.

``agree_phat_<timing>`` asks the other timing instead of PHAT's peak shape: where the
two peaks lie within ``agree_lags`` lags of each other they found the same source, and
PHAT's correlation (the sharper peak, the finer sub-sample refinement) is taken; where
they disagree the other timing's, which is the one trained or built against the
robot's noise. PHAT's clear peak on the noise (the case ``phat_or`` trusts) is a
disagreement, so it goes to the other timing.

Either switch's confidence (the track's ``confidence`` column, what a gate with
``confidence_timing = "own"`` reads) is by default the peak ratio of the correlation
it chose, so one frame's is PHAT's and the next the other timing's, two scales (held
out on kemar-dev PHAT's peak ratios run far above the network's). With
``switch_confidence = "base"`` it is the other timing's peak ratio on every frame, as
when that timing runs alone: the gate then keeps the frames the timing alone would
keep, and the switch only sharpens their estimate.
"""
from typing import Tuple, Type

import torch
from torch import Tensor

from ..functional.framing import FrameGeometry
from ..functional.itd import MIN_CONFIDENCE, gcc_from_spectra, peak_lag, peak_ratio
from .base import Weighting, Wrapped, wrapped

SWITCH_CONFIDENCES = ("chosen", "base")


def check_switch_confidence(name: str) -> None:
    """A clear error unless ``name`` is one of :data:`SWITCH_CONFIDENCES`."""
    if name not in SWITCH_CONFIDENCES:
        raise ValueError(f"switch_confidence must be one of {SWITCH_CONFIDENCES} ('chosen': the "
                         "peak ratio of the correlation the switch took; 'base': the other "
                         f"timing's on every frame), got {name!r}")


class PHATSwitch(Wrapped):
    """PHAT's correlation or the base timing's per frame, by :meth:`choose`; its
    confidence that of the chosen correlation or the base's (``switch_confidence``)."""

    def __init__(self, geometry: FrameGeometry, switch_confidence: str = "chosen", **base_options):
        super().__init__(geometry, **base_options)
        check_switch_confidence(switch_confidence)
        self.base_confidence = switch_confidence == "base"

    def state_width(self) -> int:
        return self.base_width

    def switch(self, spectra: Tensor, basis: Tensor, other: Tensor) -> Tuple[Tensor, Tensor]:
        """``(..., frames, 2K + 1)``: PHAT's correlation or ``other``, per frame, and
        ``(..., frames)`` whether PHAT's was taken."""
        raise NotImplementedError

    def choose(self, spectra: Tensor, basis: Tensor, other: Tensor) -> Tensor:
        """``(..., frames, 2K + 1)``: PHAT's correlation or ``other``, per frame."""
        return self.switch(spectra, basis, other)[0]

    def reported(self, ratio: Tensor, took_phat: Tensor) -> Tensor:
        """The ``(..., frames)`` confidence reported for the peak ratios ``ratio`` (of the
        chosen correlation or the base's), given where PHAT's was taken: ``ratio``."""
        return ratio

    def correlation(self, frames: Tensor, spectra: Tensor, basis: Tensor) -> Tensor:
        return self.choose(spectra, basis, self.base.correlation(frames, spectra, basis))

    def sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                 state: Tensor) -> Tuple[Tensor, Tensor]:
        corr, carried = self.base_sequence(frames, spectra, basis, state)
        return self.choose(spectra, basis, corr), carried

    def scored_sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                        state: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        corr, carried = self.base_sequence(frames, spectra, basis, state)
        chosen, took_phat = self.switch(spectra, basis, corr)
        return chosen, self.reported(peak_ratio(corr if self.base_confidence else chosen), took_phat), carried


class SurePHAT(PHATSwitch):
    """Base of the ``phat_or_<timing>`` methods; :func:`phat_or` makes one per timing."""

    def __init__(self, geometry: FrameGeometry, min_confidence: float = MIN_CONFIDENCE,
                 switch_confidence: str = "chosen", **base_options):
        super().__init__(geometry, switch_confidence, **base_options)
        self.min_confidence = float(min_confidence)

    def switch(self, spectra: Tensor, basis: Tensor, other: Tensor) -> Tuple[Tensor, Tensor]:
        """PHAT's correlation where its peak ratio exceeds ``min_confidence``, ``other``
        elsewhere."""
        phat = gcc_from_spectra(spectra, basis, "phat")
        sure = peak_ratio(phat) > self.min_confidence
        return torch.where(sure.unsqueeze(-1), phat, other), sure


def phat_or(base: Type[Weighting]) -> Type[Weighting]:
    """The timing ``phat_or_<base.name>`` (module docstring)."""
    return wrapped(SurePHAT, base, f"phat_or_{base.name}",
                   ("min_confidence", "switch_confidence"),
                   f"PHAT where PHAT is sure, ``{base.name}`` elsewhere (module docstring).",
                   f"PHATOr{base.__name__}", needs_spectra=True, stateful=base.stateful)


def check_disagree_confidence(value: float) -> None:
    """A clear error unless ``value`` is in ``(0, 1]``."""
    if not 0.0 < value <= 1.0:
        raise ValueError(f"disagree_confidence must be in (0, 1] (1: a disagreeing frame's "
                         f"confidence as it is), got {value!r}")


class AgreePHAT(PHATSwitch):
    """Base of the ``agree_phat_<timing>`` methods; :func:`agree_phat` makes one per timing.

    ``disagree_confidence`` ``s`` in ``(0, 1]``: on a frame where the two disagree (the
    other timing's correlation taken) the confidence is ``1 + s (r - 1)`` for its peak
    ratio ``r``, so a gate on the confidence asks more of a frame that only the other
    timing supports. Why: held out on kemar-dev, the quiet r01's loss against PHAT is two
    such frames of weak speech, the network's peak ratio 1.2-1.3 against PHAT's clear
    peak on the talker (benchmarks/README.md). 1, the default, leaves it as it is."""

    def __init__(self, geometry: FrameGeometry, agree_lags: int = 1,
                 switch_confidence: str = "chosen", disagree_confidence: float = 1.0,
                 **base_options):
        super().__init__(geometry, switch_confidence, **base_options)
        check_disagree_confidence(disagree_confidence)
        self.agree_lags = float(agree_lags)
        self.disagree_confidence = float(disagree_confidence)

    def switch(self, spectra: Tensor, basis: Tensor, other: Tensor) -> Tuple[Tensor, Tensor]:
        """PHAT's correlation where its refined peak lag is within ``agree_lags`` of
        ``other``'s, ``other`` elsewhere."""
        phat = gcc_from_spectra(spectra, basis, "phat")
        agree = (peak_lag(phat) - peak_lag(other)).abs() <= self.agree_lags + 1e-6
        return torch.where(agree.unsqueeze(-1), phat, other), agree

    def reported(self, ratio: Tensor, took_phat: Tensor) -> Tensor:
        """``ratio`` where the two agree, ``1 + disagree_confidence (ratio - 1)`` elsewhere."""
        return torch.where(took_phat, ratio, 1.0 + self.disagree_confidence * (ratio - 1.0))


def agree_phat(base: Type[Weighting]) -> Type[Weighting]:
    """The timing ``agree_phat_<base.name>`` (module docstring)."""
    return wrapped(AgreePHAT, base, f"agree_phat_{base.name}",
                   ("agree_lags", "switch_confidence", "disagree_confidence"),
                   f"PHAT where it agrees with ``{base.name}``, ``{base.name}`` elsewhere "
                   "(module docstring).", f"AgreePHAT{base.__name__}", needs_spectra=True,
                   stateful=base.stateful)
