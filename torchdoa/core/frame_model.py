"""The frame model: the one place that turns frames into ITDs and selection ratios.

A :class:`FrameModel` is built from one :class:`~torchdoa.io.config.Params` (the
pipeline, the streaming module) or from lists of method names (the grid and TPE
lattice). It owns the validated :class:`~torchdoa.functional.framing.FrameGeometry`,
the GCC lag basis, and its timing methods and selectors as submodules (their kernels
and model weights as buffers). Everything else calls it:

- :meth:`FrameModel.block`: per block of frames, the two channels' spectra once
  (when any method needs them), every timing method's ITD and the confidence of its
  peak (:func:`~torchdoa.functional.itd.peak_ratio`; and the state a stateful one
  carries after each frame) and every selector's rows; in two halves,
  :meth:`FrameModel.timings` and :meth:`FrameModel.selector_rows`, which a stream may
  run in consecutive chunks;
- :meth:`FrameModel.ratios`: each selector's ratio of consecutive frames from their
  rows and the previous frame's row (the only place the onset, learned and silero
  rules run);
- :meth:`FrameModel.features`: whole framed recordings, block by block (blocks
  sized to stay in cache, the stateful weightings' state carried from block to block),
  for the offline pipeline and the lattice.

A stream's state between frames is one vector, :meth:`FrameModel.frame_state`: the
last frame's selector rows followed by the weightings' carried states.
"""
from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from ..functional.framing import FrameGeometry, check_finite, frame_signal, history_frames, num_frames
from ..functional.itd import frame_spectra, frequency_band, lag_basis, max_lag, peak_lag
from ..functional.voice import mono_mix
from ..io.config import Params
from ..selectors import get_selector
from ..selectors.base import stream_start_ratio
from ..weightings import get_weighting

# Samples per channel in one block of frames: about 1e5 keeps a block's spectra and
# their element-wise temporaries in a core's L2 cache (measured: 0.1 s to 1.0 s frames
# were fastest between 0.5e5 and 2e5; 128 frames of 0.34 s ran 1.3x slower).
BLOCK_SAMPLES = 1 << 17


def block_frames(frame_length: int) -> int:
    """Frames per block for frames of ``frame_length`` samples, between 4 and 256."""
    return max(4, min(256, BLOCK_SAMPLES // max(frame_length, 1)))


def method_options(cls, params: Any) -> Dict[str, Any]:
    """The options a weighting or selector class declares, read from ``params``."""
    return {name: getattr(params, name) for name in cls.options}


class FrameModel(nn.Module):
    """Timing methods and selectors over one frame geometry (module docstring).

    Args:
        geometry: the frame, hop, lag range and history window.
        timings, voices: registered names (:mod:`torchdoa.weightings`,
            :mod:`torchdoa.selectors`).
        params: where each method's declared ``options`` are read (a ``Params``).
        dtype: of the fixed matrices and weights (float32 or float64).
        models: by method name, the ``model`` a selector or weighting that
            ``needs_model`` is built with (e.g. one trained in memory for a fold) instead
            of its file.
    """

    def __init__(self, geometry: FrameGeometry, timings: Sequence[str], voices: Sequence[str],
                 params: Any = None, models: Optional[Dict[str, nn.Module]] = None,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        self.geometry = geometry
        self.sample_rate = int(geometry.sample_rate)
        self.frame_length = int(geometry.frame_length)
        self.hop = int(geometry.hop)
        self.max_lag = int(geometry.max_lag)
        self.history_length = int(geometry.history_length)
        self.timing_names: List[str] = list(timings)
        self.voice_names: List[str] = list(voices)
        models = models or {}
        w_classes = [get_weighting(t) for t in self.timing_names]
        s_classes = [get_selector(v) for v in self.voice_names]
        self.weightings = nn.ModuleList([
            cls(geometry, **method_options(cls, params),
                **({"model": models[t]} if cls.needs_model and t in models else {}))
            for t, cls in zip(self.timing_names, w_classes, strict=True)])
        self.selectors = nn.ModuleList([
            cls(geometry, **method_options(cls, params),
                **({"model": models[v]} if cls.needs_model and v in models else {}))
            for v, cls in zip(self.voice_names, s_classes, strict=True)])
        self.needs_spectra = (any(c.needs_spectra for c in w_classes)
                              or any(c.needs_spectra for c in s_classes))
        self.needs_history = any(c.needs_history for c in s_classes)
        self.stream_level = [bool(c.stream_level) for c in s_classes]
        # the first selector's speech detector, the one the tracker reads (the pipeline's
        # selection is the first's too)
        self.detects_speech = bool(s_classes[0].detects_speech) if s_classes else False
        self.stateful = [bool(c.stateful) for c in w_classes]
        # Selectors whose rows hold the timing's own peak confidence (confidence_timing
        # "own"): their selection depends on the timing, computed with one timing at a
        # time (block() gives them the first's: a stream has one).
        self.reads_timing = [bool(s.reads_timing_confidence()) for s in self.selectors]

        self.row_widths: List[int] = [int(s.width()) for s in self.selectors]
        self.state_widths: List[int] = [int(w.state_width()) for w in self.weightings]
        self.register_buffer("basis", correlation_basis(geometry, params, torch.float64),
                             persistent=False)
        # What at_hop rebuilds from; the weightings' options, for the lattice's cache keys.
        self.params = params
        self.models = models
        self.options = repr(sorted({k: v for cls in w_classes
                                    for k, v in method_options(cls, params).items()}.items()))
        self._at_hop: Dict[Tuple[int, str], FrameModel] = {}
        # The fixed matrices are computed in float64 and cast once, as the functions do.
        self.to(dtype)

    @classmethod
    def from_params(cls, params: Any, sample_rate: int, model: Optional[nn.Module] = None,
                    dtype: torch.dtype = torch.float32,
                    weighting: Optional[nn.Module] = None) -> "FrameModel":
        """The model of one parameter set: its timing method (built with ``weighting``
        where it takes a model) and its selector (with ``model`` where it takes one)."""
        models = {params.voice: model} if model is not None else {}
        if weighting is not None:
            models[params.timing] = weighting
        return cls(geometry_of(params, sample_rate), [params.timing], [params.voice], params,
                   models, dtype)

    @torch.jit.unused
    def at_hop(self, hop: int, timing: str) -> "FrameModel":
        """The model of the stateful weighting ``timing`` alone for frames ``hop``
        samples apart (its time constants are in seconds, so its state depends on the
        hop): the lattice runs each step's stateful ITDs with it."""
        key = (hop, timing)
        if key not in self._at_hop:
            geometry = FrameGeometry(self.sample_rate, self.frame_length, hop, self.max_lag,
                                     self.history_length)
            self._at_hop[key] = FrameModel(geometry, [timing], [], self.params, self.models,
                                           dtype=self.basis.dtype)
        return self._at_hop[key]

    def widths(self) -> List[int]:
        """Each selector's row length ``S``."""
        return list(self.row_widths)

    def state_width(self) -> int:
        """Length of :meth:`frame_state`: every selector's ``S`` and weighting's ``R``."""
        return sum(self.row_widths) + sum(self.state_widths)

    def frame_state(self, rows: List[Tensor], carried: List[Tensor]) -> Tensor:
        """``(..., frames, S)`` rows and ``(..., frames, R)`` carried states ->
        ``(..., frames, state_width)``, what a stream keeps of its last frame."""
        return torch.cat(rows + carried, -1)

    def split_state(self, state: Tensor) -> Tuple[List[Tensor], List[Tensor]]:
        """:meth:`frame_state`'s ``(..., state_width)`` -> the selectors' previous rows
        ``(..., S)`` and the weightings' states ``(..., R)``."""
        out: List[Tensor] = []
        at = 0
        for width in self.row_widths + self.state_widths:
            out.append(state[..., at:at + width])
            at += width
        n = len(self.row_widths)
        return out[:n], out[n:]

    def block(self, frames: Tensor, history: Tensor, states: List[Tensor]
              ) -> Tuple[List[Tensor], List[Tensor], List[Tensor], List[Tensor]]:
        """``(..., frames, 2, L)`` -> per timing method ``(..., frames)`` ITD in seconds,
        ``(..., frames)`` peak confidence and ``(..., frames, R)`` carried states
        (continuing from ``states``, each ``(..., R)``); per selector
        ``(..., frames, S)`` rows. ``history``: ``(..., frames, W)`` (an empty tensor
        unless a selector needs it). :meth:`timings` then :meth:`selector_rows`."""
        spectra, taus, confidences, carried = self.timings(frames, states)
        return taus, confidences, self.selector_rows(frames, spectra, history, confidences), carried

    def timings(self, frames: Tensor, states: List[Tensor]
                ) -> Tuple[Tensor, List[Tensor], List[Tensor], List[Tensor]]:
        """The first half of :meth:`block`: ``(..., frames, 2, L)`` -> the frames'
        ``(..., frames, 2, 2, bins)`` spectra (empty when no method needs them) and, per
        timing method, ITDs, confidences and carried states as :meth:`block`'s."""
        spectra = frame_spectra(frames) if self.needs_spectra else frames.new_empty(0)
        basis = self.basis.to(frames.dtype)
        taus: List[Tensor] = []
        confidences: List[Tensor] = []
        carried: List[Tensor] = []
        for i, w in enumerate(self.weightings):
            corr, confidence, after = w.scored_sequence(frames, spectra, basis, states[i])
            taus.append(peak_lag(corr) / float(self.sample_rate))
            confidences.append(confidence)
            carried.append(after)
        return spectra, taus, confidences, carried

    def selector_rows(self, frames: Tensor, spectra: Tensor, history: Tensor,
                      confidences: List[Tensor]) -> List[Tensor]:
        """The second half of :meth:`block`: per selector ``(..., frames, S)`` rows of the
        frames, their :meth:`timings` spectra and the first timing's confidences."""
        basis = self.basis.to(frames.dtype)
        rows: List[Tensor] = []
        for s in self.selectors:
            row = s.scores(frames, spectra, basis, history)
            if len(confidences) > 0:
                row = s.with_timing_confidence(row, confidences[0])
            rows.append(row)
        return rows

    def ratios(self, rows: List[Tensor], previous: List[Tensor], has_previous: Tensor,
               starts: Tensor) -> List[Tensor]:
        """Each selector's ``(..., frames)`` ratio from its ``(..., frames, S)`` rows and
        ``previous`` ``(..., S)`` row; ``starts`` ``(frames,)`` are the frames' first
        samples."""
        out: List[Tensor] = []
        for i, s in enumerate(self.selectors):
            out.append(s.ratio(rows[i], previous[i], has_previous, starts))
        return out

    # --- offline: whole recordings -------------------------------------------------

    def history(self, audio: Tensor) -> Optional[Tensor]:
        """``(..., 2, time) -> (..., frames, W)`` windows, None when no selector needs them."""
        if not self.needs_history:
            return None
        return history_frames(mono_mix(audio), self.frame_length, self.hop, self.history_length)

    def features(self, frames: Tensor, history: Optional[Tensor] = None, block: int = 0,
                 timings: Optional[List[int]] = None, voices: Optional[List[int]] = None,
                 timing_confidence: bool = True) -> Tuple[Tensor, List[Tensor], Tensor]:
        """Every frame's ITDs and rows, ``block`` frames at a time (0: :func:`block_frames`).

        ``timings``, ``voices``: indices of the methods to compute (default all), for
        a lattice that already holds the others. A selector that reads the timing's own
        confidence gets it in its rows (exactly one timing must then be computed);
        ``timing_confidence=False`` leaves its placeholder, for a lattice that fills it
        in later (:func:`with_timing_confidence`).

        Returns ``(timings, ..., frames)`` ITD in seconds, per selector
        ``(..., frames, S)`` rows, and ``(timings, ..., frames)`` peak confidences.
        """
        if frames.dim() < 3 or frames.size(-2) != 2:
            raise ValueError(f"expected frames shaped (..., frames, 2, L), got {list(frames.shape)}")
        if frames.size(-1) != self.frame_length:
            raise ValueError(f"frames of {frames.size(-1)} samples, the model's are "
                             f"{self.frame_length}")
        check_finite(frames, "frames")
        ti = list(range(len(self.weightings))) if timings is None else list(timings)
        vi = list(range(len(self.selectors))) if voices is None else list(voices)
        own = timing_confidence and any(self.reads_timing[i] for i in vi)
        if own and len(ti) != 1:
            names = [self.voice_names[i] for i in vi if self.reads_timing[i]]
            raise ValueError(f"the selectors {names} read the timing method's own confidence "
                             "(confidence_timing 'own'): they select with one timing at a "
                             f"time, not {[self.timing_names[i] for i in ti]}")
        weightings = [self.weightings[i] for i in ti]
        selectors = [self.selectors[i] for i in vi]
        if any(s.needs_history for s in selectors) and history is None:
            raise ValueError(f"the selectors {self.voice_names} need the history windows")
        spectra_needed = (any(w.needs_spectra for w in weightings)
                          or any(s.needs_spectra for s in selectors))
        empty = frames.new_empty(0)
        basis = self.basis.to(frames.dtype)
        n = frames.size(-3)
        block = block if block > 0 else block_frames(self.frame_length)
        lead = list(frames.shape[:-3])
        # A stream's first frame continues from the zero state, as in StreamingDOA.
        states = [frames.new_zeros(lead + [w.state_width()]) for w in weightings]
        taus: List[List[Tensor]] = []
        confs: List[List[Tensor]] = []
        rows: List[List[Tensor]] = []
        # The scripted block() loops over every method (TorchScript cannot index a
        # ModuleList by a variable); offline a subset is computed in this loop.
        for start in range(0, max(n, 1), block):
            blk = frames[..., start:start + block, :, :].contiguous()
            hist = empty if history is None else history[..., start:start + block, :].to(
                frames.dtype).contiguous()
            spectra = frame_spectra(blk) if spectra_needed else empty
            out = [w.scored_sequence(blk, spectra, basis, st)
                   for w, st in zip(weightings, states, strict=True)]
            if blk.size(-3):
                states = [after[..., -1, :] for _, _, after in out]
            taus.append([peak_lag(corr) / float(self.sample_rate) for corr, _, _ in out])
            confs.append([conf for _, conf, _ in out])
            rows.append([s.scores(blk, spectra, basis, hist) for s in selectors])
        def stacked(parts: List[List[Tensor]]) -> Tensor:
            if not ti:
                return frames.new_zeros([0] + lead + [n])
            return torch.stack([torch.cat([p[i] for p in parts], -1) for i in range(len(ti))])

        row_out = [torch.cat([r[i] for r in rows], -2) for i in range(len(vi))]
        tau_out, conf_out = stacked(taus), stacked(confs)
        if own:
            row_out = self.with_timing_confidence(row_out, conf_out[0], vi)
        return tau_out, row_out, conf_out

    def with_timing_confidence(self, rows: List[Tensor], confidence: Tensor,
                               voices: Optional[List[int]] = None) -> List[Tensor]:
        """The rows of the selectors ``voices`` (indices, default all; each
        ``(..., frames, S)``) with the timing's ``(..., frames)`` peak confidence put in
        where a selector reads it (``confidence_timing = "own"``)."""
        vi = list(range(len(self.selectors))) if voices is None else list(voices)
        return [self.selectors[i].with_timing_confidence(r, confidence) if self.reads_timing[i] else r
                for r, i in zip(rows, vi, strict=True)]

    def sequence_ratio(self, index: int, rows: Tensor, hop: int) -> Tensor:
        """Selector ``index``'s ratio of ``(..., frames, S)`` rows of consecutive frames,
        ``hop`` samples apart, that start a stream (no previous frame)."""
        return stream_start_ratio(self.selectors[index], rows, hop)

    def sequence_ratios(self, rows: List[Tensor], hop: Optional[int] = None) -> List[Tensor]:
        """:meth:`sequence_ratio` of every selector (``hop`` default the model's)."""
        hop = self.hop if hop is None else hop
        return [self.sequence_ratio(i, r, hop) for i, r in enumerate(rows)]

    def speech(self, starts: Tensor) -> Tensor:
        """In a stream, the first selector's :meth:`~torchdoa.selectors.base.Selector.speech`
        of the frames starting at ``starts`` ``(frames,)``: ``(frames,)`` bool, all true
        without a detector."""
        # TorchScript calls a ModuleList's modules' methods only inside a loop over it
        for i, s in enumerate(self.selectors):
            if i == 0:
                return s.speech(starts)
        return torch.ones(starts.shape, dtype=torch.bool)

    def offline_speech(self, audio: Tensor) -> Optional[Tensor]:
        """The first selector's speech detector's say on every frame of ``(2, time)``
        audio, ``(frames,)`` bool; None where it has no detector."""
        if not self.detects_speech:
            return None
        frames = num_frames(audio.size(-1), self.frame_length, self.hop)
        return self.selectors[0].offline_speech(audio, self.hop, frames)

    def offline(self, audio: Tensor, block: int = 0) -> Tuple[Tensor, Tensor, Tensor]:
        """``(..., 2, time)`` -> ``(timings, ..., frames)`` ITD in seconds,
        ``(voices, ..., frames)`` ratios and ``(timings, ..., frames)`` peak
        confidences: the offline pipeline."""
        frames = frame_signal(audio, self.frame_length, self.hop)
        tau, rows, confidence = self.features(frames, self.history(audio), block)
        ratios = []
        for i, s in enumerate(self.selectors):
            if not self.stream_level[i]:
                ratios.append(self.sequence_ratio(i, rows[i], self.hop))
                continue
            if audio.dim() != 2:
                raise ValueError(f"the {s.name} selector takes one (2, time) recording at a time")
            ratios.append(s.offline_ratio(audio, self.hop, rows[i]).to(tau.dtype))
        lead = list(frames.shape[:-3]) + [frames.size(-3)]
        ratio = torch.stack(ratios) if ratios else frames.new_zeros([0] + lead)
        return tau, ratio, confidence


def correlation_basis(geometry: FrameGeometry, params: Any = None,
                      dtype: torch.dtype = torch.float32) -> Tensor:
    """``(2, L + 1, 2K + 1)``: :func:`~torchdoa.functional.itd.lag_basis` of the frames of
    ``geometry``, over the frequency band of ``params`` (``min_freq_hz``, ``max_freq_hz``;
    the whole band without them): the one basis every correlation of a pipeline, its
    stream and its training is taken through."""
    n_fft = 2 * geometry.frame_length
    band = frequency_band(n_fft, geometry.sample_rate, float(getattr(params, "min_freq_hz", 0.0)),
                          float(getattr(params, "max_freq_hz", 0.0)))
    return lag_basis(n_fft, geometry.max_lag, dtype, band)


def geometry_of(params: Any, sample_rate: int) -> FrameGeometry:
    """The frame geometry of a ``Params`` at ``sample_rate``."""
    return FrameGeometry.of(params.frame_s, params.step, sample_rate,
                            max_lag(params.ear_distance_m, sample_rate, params.c),
                            params.history_s)


def frame_features(frames: Tensor, sample_rate: int, max_lag: int, timing: str = "phat",
                   voice: str = "srmr", block: int = 0, history: Optional[Tensor] = None,
                   params: Any = None) -> Tuple[Tensor, Tensor]:
    """ITD and selection ratio of every frame of one framing, for a caller holding
    frames rather than a ``Params``.

    Args:
        frames: ``(..., frames, 2, L)`` consecutive frames (the power onsets compare
            neighbours along ``frames``).
        timing, voice: registered names; the options they declare are read from
            ``params`` (a ``Params``; default: its defaults).
        history: ``(..., frames, W)`` windows for the history selectors.

    Returns:
        ``(..., frames)`` ITD in seconds and ``(..., frames)`` ratio.
    """
    params = Params() if params is None else params
    length = frames.size(-1)
    width = length if history is None else history.size(-1)
    geometry = FrameGeometry(int(sample_rate), length, length, int(max_lag), width)
    model = FrameModel(geometry, [timing], [voice], params, dtype=frames.dtype)
    tau, rows, _ = model.features(frames, history, block)
    return tau[0], model.sequence_ratios(rows)[0]
