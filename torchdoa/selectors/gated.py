"""Selectors gated by the confidence (``srmr+confidence``, ``learned+confidence``) or by
silero-vad's speech probability (``srmr+silero``, ``srmr+confidence+silero``).

A frame passes when its selector keeps it and its correlation's confidence
(:func:`~torchdoa.functional.itd.peak_ratio`, as the ``confidence`` selector reads it:
PHAT's by default, the timing method's own with ``confidence_timing = "own"``)
exceeds ``min_confidence``: the selector says "speech", the confidence says "one clear
direction". The ratio is the inner selector's where the confidence is above
``min_confidence`` and 0 elsewhere, so the thresholds that the grid, TPE and
``compare`` fit are the inner selector's own (any ``low >= 0`` rejects a gated frame;
a probability selector's ``p > 0.5`` does too). The default ``min_confidence = 2``
(the peak at least twice its strongest rival) is a definition, not a fitted value.

The silero gate is the same with silero-vad's speech probability of the frame
(:class:`~torchdoa.selectors.silero.SileroSelector`) above ``min_speech_probability``
(default 0.5, silero's own decision): the paper's ratio then picks the frames whose
DOA is good among those a strong speech detector calls speech, where on its own it
also passes the fan's and the foley's frames whose modulation looks like speech. The
gate reads the whole stream (silero's recurrent state), so the gated selector is
stream-level: exported with TorchScript only, as ``silero`` is.
"""
from typing import Optional, Tuple, Type

import torch
from torch import Tensor, nn

from ..functional.framing import FrameGeometry
from ..functional.itd import MIN_CONFIDENCE, SCOT_WIDTH
from .base import Selector, stream_start_ratio
from .confidence import ConfidenceSelector
from .silero import SileroSelector

MIN_SPEECH_PROBABILITY = 0.5


class ConfidenceGated(Selector):
    """Base of the gated selectors; :func:`confidence_gated` makes one per selector."""

    inner_class: Type[Selector] = Selector
    needs_spectra = True
    gate_options: Tuple[str, ...] = ("min_confidence", "confidence_timing", "scot_width")

    def __init__(self, geometry: FrameGeometry, min_confidence: float = MIN_CONFIDENCE,
                 confidence_timing: str = "phat", scot_width: int = SCOT_WIDTH,
                 model: Optional[nn.Module] = None, **inner_options):
        super().__init__(geometry)
        self.inner = _inner(self.inner_class, geometry, model, inner_options)
        self.gate = ConfidenceSelector(geometry, confidence_timing, scot_width)
        self.min_confidence = float(min_confidence)
        self.inner_width = int(self.inner.width())

    def width(self) -> int:
        return self.inner_width + 1

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        return torch.cat([self.inner.scores(frames, spectra, basis, history),
                          self.gate.scores(frames, spectra, basis, history)], -1)

    def reads_timing_confidence(self) -> bool:
        return self.gate.own

    def with_timing_confidence(self, scores: Tensor, confidence: Tensor) -> Tensor:
        if not self.gate.own:
            return scores
        return torch.cat([scores[..., :self.inner_width],
                          self.gate.with_timing_confidence(scores[..., self.inner_width:],
                                                           confidence)], -1)

    def ratio(self, scores: Tensor, previous: Tensor, has_previous: Tensor,
              starts: Tensor) -> Tensor:
        n = self.inner_width
        r = self.inner.ratio(scores[..., :n], previous[..., :n], has_previous, starts)
        return torch.where(scores[..., n] > self.min_confidence, r, torch.zeros_like(r))


def _inner(cls: Type[Selector], geometry: FrameGeometry, model: Optional[nn.Module],
           options: dict) -> Selector:
    """A gate's inner selector, built with ``model`` where one is given."""
    return cls(geometry, **options, **({"model": model} if model is not None else {}))


def _gated_class(inner: Type[Selector], base: Type[Selector], suffix: str, by: str,
                 **attrs) -> Type[Selector]:
    """The class ``<inner.name>+<suffix>``: ``base`` around ``inner``, declaring what
    ``inner`` needs (``attrs`` add or override) and both their options."""
    if inner.stream_level:
        raise ValueError(f"the {inner.name} selector decides from the whole stream and "
                         "cannot be gated frame by frame")
    declared = {"name": f"{inner.name}+{suffix}", "inner_class": inner,
                "needs_history": inner.needs_history, "needs_previous": inner.needs_previous,
                "probability": inner.probability, "needs_model": inner.needs_model,
                "options": tuple(dict.fromkeys(inner.options + base.gate_options)),
                "__doc__": f"``{inner.name}`` gated by {by} (module docstring)."}
    return type(f"{inner.__name__}{base.__name__}", (base,), {**declared, **attrs})


def confidence_gated(inner: Type[Selector]) -> Type[Selector]:
    """The selector ``<inner.name>+confidence``: ``inner`` gated by the confidence."""
    return _gated_class(inner, ConfidenceGated, "confidence", "the confidence")


class SileroGated(Selector):
    """Base of the silero-gated selectors; :func:`silero_gated` makes one per selector."""

    inner_class: Type[Selector] = Selector
    stream_level = True
    detects_speech = True
    gate_options: Tuple[str, ...] = ("min_speech_probability",)

    def __init__(self, geometry: FrameGeometry, min_speech_probability: float = MIN_SPEECH_PROBABILITY,
                 model: Optional[nn.Module] = None, **inner_options):
        super().__init__(geometry)
        self.inner = _inner(self.inner_class, geometry, model, inner_options)
        self.vad_gate = SileroSelector(geometry)
        self.min_speech_probability = float(min_speech_probability)

    def width(self) -> int:
        return int(self.inner.width())

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        return self.inner.scores(frames, spectra, basis, history)

    def reads_timing_confidence(self) -> bool:
        return self.inner.reads_timing_confidence()

    def with_timing_confidence(self, scores: Tensor, confidence: Tensor) -> Tensor:
        return self.inner.with_timing_confidence(scores, confidence)

    def _gated(self, inner_ratio: Tensor, speech: Tensor) -> Tensor:
        speech = speech.to(inner_ratio.dtype)
        return torch.where(speech > self.min_speech_probability, inner_ratio, torch.zeros_like(inner_ratio))

    def ratio(self, scores: Tensor, previous: Tensor, has_previous: Tensor,
              starts: Tensor) -> Tensor:
        r = self.inner.ratio(scores, previous, has_previous, starts)
        return self._gated(r, self.vad_gate.ratio(scores, previous, has_previous, starts))

    def offline_ratio(self, audio: Tensor, hop: int, rows: Tensor) -> Tensor:
        return self._gated(stream_start_ratio(self.inner, rows, hop),
                           self.vad_gate.offline_ratio(audio, hop, rows))

    def speech(self, starts: Tensor) -> Tensor:
        # the gate's own decision
        p = self.vad_gate.ratio(torch.zeros(0), torch.zeros(0), torch.zeros((), dtype=torch.bool), starts)
        return p > self.min_speech_probability

    def offline_speech(self, audio: Tensor, hop: int, frames: int) -> Tensor:
        p = self.vad_gate.offline_ratio(audio, hop, torch.zeros(0))[:frames]
        return p > self.min_speech_probability

    @torch.jit.export
    def reset(self) -> None:
        self.vad_gate.reset()

    @torch.jit.export
    def observe(self, chunk: Tensor) -> None:
        self.vad_gate.observe(chunk)


def silero_gated(inner: Type[Selector]) -> Type[Selector]:
    """The selector ``<inner.name>+silero``: ``inner`` gated by silero-vad (module docstring)."""
    return _gated_class(inner, SileroGated, "silero", "silero-vad", needs_spectra=inner.needs_spectra)
