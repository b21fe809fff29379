"""The lattice of one frame size: every step's frames at once.

For a frame size, every step size's frame starts lie on one lattice (hop ``g = gcd``
of the hops), so each lattice frame's ITDs and selector rows are computed once, by
the :class:`~torchdoa.core.frame_model.FrameModel`, the first time a step needs
them; a step's frames are every ``m``-th lattice frame and its ratios come from
their rows (previous-frame onsets included, over the step's own frames).

A stateful weighting's ITD depends on the frames before it at the step's own hop,
so it is computed per step over that step's frames (a strided view of the lattice,
no copy) and cached by step.
"""
import math
from dataclasses import dataclass, field
from functools import reduce
from typing import Dict, List, Optional, Sequence, Tuple

import torch

from ..core.frame_model import FrameModel
from ..functional.framing import frame_geometry, frame_signal, history_frames
from ..functional.voice import mono_mix
from ..io.dataset import Recording


@dataclass
class LatticeCache:
    """One recording's features on the lattice frames of one frame size, each lattice
    frame computed the first time a step needs it (the grid takes every lattice frame
    at once; TPE tries many steps per frame size, and 1000 trials on kemar-dev need
    2.2x fewer frames than framing by framing)."""

    rec: Recording
    lattice: int
    frames: torch.Tensor  # (n, 2, L), a view of the audio
    audio: torch.Tensor  # (2, time)
    # (n, W) windows ending with each lattice frame, built when a selector first needs them
    history: Optional[torch.Tensor] = None
    # "tau:<t>", "conf:<t>" (its peak confidence), "rows:<v>"; a stateful weighting's
    # "tau:<t>@<m>", "conf:<t>@<m>" per step m
    values: Dict[str, torch.Tensor] = field(default_factory=dict)
    done: Dict[str, torch.Tensor] = field(default_factory=dict)  # same keys -> bool (n,)


def lattice_cache(rec: Recording, audio: torch.Tensor, length: int, lattice: int) -> LatticeCache:
    """An empty :class:`LatticeCache` for frames of ``length`` on hop ``lattice``."""
    return LatticeCache(rec, lattice, frame_signal(audio, length, lattice), audio)


def lattice_take(cache: LatticeCache, idx: torch.Tensor, model: FrameModel,
                 timings: Sequence[str], voices: Sequence[str], chunk: int = 0
                 ) -> Tuple[torch.Tensor, List[torch.Tensor]]:
    """The lattice features at positions ``idx`` (``(k,)``) of the ``model``'s methods
    named in ``timings`` and ``voices``, computing the missing ones ``chunk`` frames at
    a time (0: about 4e6 samples per channel, which bounds the gathered copy).

    Returns ``(T, k)`` ITD and per voice ``(k, S)`` rows.
    """
    n = cache.frames.size(0)
    ti = [model.timing_names.index(t) for t in timings]
    vi = [model.voice_names.index(v) for v in voices]
    widths = model.widths()
    if idx.numel() == 0:  # a recording shorter than one frame
        empty = cache.frames.new_zeros(0)
        return empty.new_zeros(len(ti), 0), [empty.new_zeros(0, widths[i]) for i in vi]
    keys = ["tau:" + t for t in timings] + ["rows:" + v for v in voices]
    for key in keys:
        if key not in cache.done:
            cache.done[key] = torch.zeros(n, dtype=torch.bool)
    missing = torch.zeros(idx.numel(), dtype=torch.bool)
    for key in keys:
        missing |= ~cache.done[key][idx]
    todo = idx[missing]
    need_t = [i for i, t in zip(ti, timings, strict=True)
              if not bool(cache.done["tau:" + t][todo].all())]
    need_v = [i for i, v in zip(vi, voices, strict=True)
              if not bool(cache.done["rows:" + v][todo].all())]
    history = any(model.selectors[i].needs_history for i in need_v)
    if history and cache.history is None:
        # The windows of every step's frames end where the lattice frames end.
        cache.history = history_frames(mono_mix(cache.audio), cache.frames.size(-1),
                                       cache.lattice, model.history_length)
    chunk = chunk or max(1, (1 << 22) // cache.frames.size(-1))
    for start in range(0, todo.numel(), chunk):
        pos = todo[start:start + chunk]
        # A selector reading the timing's own confidence keeps its placeholder here, so
        # that its cached rows serve every timing; lattice_step fills it in.
        tau, rows, conf = model.features(cache.frames[pos], cache.history[pos] if history else None,
                                         timings=need_t, voices=need_v, timing_confidence=False)
        out = [("tau:" + model.timing_names[i], tau[j]) for j, i in enumerate(need_t)]
        out += [("conf:" + model.timing_names[i], conf[j]) for j, i in enumerate(need_t)]
        out += [("rows:" + model.voice_names[i], rows[j]) for j, i in enumerate(need_v)]
        for key, value in out:
            if key not in cache.values:
                cache.values[key] = value.new_zeros((n,) + tuple(value.shape[1:]))
            cache.values[key][pos] = value
            cache.done[key.replace("conf:", "tau:")][pos] = True
    tau = (torch.stack([cache.values["tau:" + t][idx] for t in timings]) if timings
           else cache.frames.new_zeros(0, idx.numel()))
    return tau, [cache.values["rows:" + v][idx] for v in voices]


def lattice_step(cache: LatticeCache, m: int, n: int, model: FrameModel,
                 timings: Sequence[str], voices: Sequence[str]
                 ) -> Tuple[torch.Tensor, List[torch.Tensor]]:
    """The features of the step taking the first ``n`` of every ``m``-th lattice frame:
    ``(T, n)`` ITD and per voice ``(n, S)`` rows, as the ``model`` gives for that
    step's own frames (a selector that reads the timing's own confidence takes the one
    timing's of ``timings``).

    The stateless methods come from :func:`lattice_take`; a stateful weighting runs
    over the step's frames in order, once per step and option set, built for the
    step's hop (:meth:`FrameModel.at_hop`).
    """
    vi = [model.voice_names.index(v) for v in voices]
    own = any(model.reads_timing[i] for i in vi)
    if own and len(timings) != 1:
        names = [v for v, i in zip(voices, vi, strict=True) if model.reads_timing[i]]
        raise ValueError(f"the selectors {names} "
                         "read the timing method's own confidence (confidence_timing 'own'): "
                         f"they select with one timing at a time, not {list(timings)}")
    plain = [t for t in timings if not model.stateful[model.timing_names.index(t)]]
    idx = torch.arange(n) * m
    tau_plain, rows = lattice_take(cache, idx, model, plain, voices)
    taus = dict(zip(plain, tau_plain, strict=True))
    confs = {t: cache.values["conf:" + t][idx] for t in plain if own and idx.numel()}
    for t in timings:
        if t in taus:
            continue
        key = f"tau:{t}@{m}:{model.options}"
        if key not in cache.values:
            frames = cache.frames[::m][:n]
            tau, _, conf = model.at_hop(cache.lattice * m, t).features(frames, voices=[])
            cache.values[key] = tau[0]
            cache.values["conf" + key[3:]] = conf[0]
        taus[t] = cache.values[key]
        confs[t] = cache.values["conf" + key[3:]]
    tau = (torch.stack([taus[t] for t in timings]) if timings
           else cache.frames.new_zeros(0, n))
    if own and idx.numel():
        rows = model.with_timing_confidence(rows, confs[timings[0]], vi)
    return tau, rows


def step_lattice(frame_s: float, steps: Sequence[float], sample_rate: int):
    """Frame length, every step's hop and their lattice (the hops' gcd) for one frame
    size: ``(L, [hop], lattice)``."""
    geo = [frame_geometry(frame_s, s, sample_rate) for s in steps]
    hops = [h for _, h in geo]
    return geo[0][0], hops, reduce(math.gcd, hops)


def step_ratio(cache: LatticeCache, model: FrameModel, voice: str, rows: torch.Tensor,
               hop: int) -> torch.Tensor:
    """The ratio of ``voice`` for the step of hop ``hop`` from the rows of its frames
    (:func:`lattice_step`): ``(frames, S) -> (frames,)``."""
    i = model.voice_names.index(voice)
    if model.stream_level[i]:
        return model.selectors[i].offline_ratio(cache.rec.audio, hop, rows).to(rows.dtype)
    return model.sequence_ratio(i, rows, hop)
