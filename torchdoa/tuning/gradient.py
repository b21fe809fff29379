"""Gradient tuning of the soft pipeline.

:func:`gradient_tune` makes the whole pipeline soft: the GCC of the learnable
``phat_beta`` weighting (one exponent per frequency band, between ``cc`` at 0 and
``phat`` at 1) or, for a noise-aware timing (:data:`NOISE_TUNABLE`), that weighting on
its causal noise estimate with its continuous options learnable (the noise time
constant, and the SNR gain's floor and over-subtraction or the whitening's loading;
the minimum-statistics window and margin decide which frames count as noise, a step
with no gradient, and stay fixed), the soft-argmax ITD, the Woodworth azimuth of the ear distance ``D``,
the sigmoid selection ``low < r < high`` (on ``log r``), and soft F1 and MSE in the
weighted objectives of Eq. 13 to 16. ``torch.optim.Adam`` tunes the band exponents
(or the noise options), ``D`` and the thresholds; every ``eval_every`` steps the hard
pipeline (:class:`torchdoa.core.pipeline.Pipeline`, the very one ``torchdoa evaluate`` runs)
scores the current parameters, and the best hard value is the result.
"""
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..core.frame_model import geometry_of, method_options
from ..core.pipeline import Pipeline
from ..functional.framing import frame_signal, frame_times
from ..functional.head import azimuth_from_itd
from ..functional.itd import (
    frame_spectra,
    frequency_band,
    gcc_from_spectra,
    lag_basis,
    max_lag,
    soft_peak_lag,
)
from ..functional.metrics import frontal_azimuth, soft_scores, weighted_objectives
from ..functional.voice import soft_select_frames
from ..io.config import Params
from ..io.dataset import Recording
from ..weightings import get_weighting

# The continuous options of each noise-aware timing that the soft pipeline tunes, with
# how an unconstrained parameter maps onto each: "positive" through exp, "unit" (in
# [0, 1)) through a sigmoid. noise_tc_s is every one's.
NOISE_TUNABLE = {
    "noise_subtracted_phat": {"noise_tc_s": "positive"},
    "snr_weighted_phat": {"noise_tc_s": "positive", "snr_floor": "unit",
                          "snr_oversubtraction": "positive"},
    "whitened_gcc": {"noise_tc_s": "positive", "whiten_loading": "positive"},
}
NOISE_BLOCK = 96  # frames per block: the noise recursion's (frames, frames) mix stays small


@dataclass
class TuningFrames:
    """What the soft pipeline needs of one recording, computed once: the frames'
    spectra ``(frames, 2, 2, bins)``, their (fixed) ratios, speech flags and true
    azimuths ``(frames,)``, and the recording's weight sigma."""

    spectra: Tensor
    ratio: Tensor
    speech: Tensor
    truth: Tensor
    weight: float
    frames: Optional[Tensor] = None  # (frames, 2, L), kept for a noise-aware timing


def tuning_frames(recordings: Sequence[Recording], params: Params,
                  dtype: torch.dtype = torch.float32) -> List[TuningFrames]:
    """:class:`TuningFrames` of every recording for the framing and voice of ``params``."""
    out = []
    for rec in recordings:
        pipe = Pipeline(params.replace(timing="phat"), rec.sample_rate, dtype)
        _, ratio = pipe.features(rec.audio)
        frames = frame_signal(rec.audio.to(dtype), pipe.frame_length, pipe.hop)
        times = frame_times(frames.size(0), pipe.frame_length, pipe.hop, rec.sample_rate)
        speech, truth = rec.labels.frames(times)
        # frontal-only estimates: a talker behind the head is scored at its mirror
        out.append(TuningFrames(frame_spectra(frames), ratio, speech, frontal_azimuth(truth).to(dtype),
                                float(rec.weight),
                                frames if params.timing in NOISE_TUNABLE else None))
    return out


def noise_correlations(d: TuningFrames, weighting: torch.nn.Module, basis: Tensor) -> Tensor:
    """``(frames, 2K + 1)``: a noise-aware ``weighting``'s correlation of every frame of
    ``d``, the noise estimate carried from the recording's start as the stream carries
    it, differentiable in the weighting's tensors (set by :func:`set_noise_options`)."""
    if d.frames is None:
        raise ValueError("these tuning frames were made for a timing without a noise estimate")
    state = torch.zeros(weighting.state_width(), dtype=d.spectra.dtype)
    out = []
    for at in range(0, d.spectra.size(0), NOISE_BLOCK):
        corr, carried = weighting.sequence(d.frames[at:at + NOISE_BLOCK],
                                           d.spectra[at:at + NOISE_BLOCK], basis, state)
        state = carried[-1]
        out.append(corr)
    return torch.cat(out)


def noise_option_values(theta: Dict[str, Tensor], timing: str) -> Dict[str, Tensor]:
    """The options (scalar tensors) that unconstrained ``theta`` stand for (:data:`NOISE_TUNABLE`)."""
    kinds = NOISE_TUNABLE[timing]
    return {k: torch.exp(t) if kinds[k] == "positive" else torch.sigmoid(t)
            for k, t in theta.items()}


def set_noise_options(weighting: torch.nn.Module, values: Dict[str, Tensor], hop_s: float) -> None:
    """Put ``values`` (:func:`noise_option_values`) into ``weighting``'s tensors, the ones
    its constructor makes of the same options, keeping the graph to them."""
    names = {"snr_floor": "floor", "snr_oversubtraction": "oversubtraction",
             "whiten_loading": "loading"}
    for k, v in values.items():
        if k == "noise_tc_s":
            weighting.decay = torch.exp(-hop_s / v)
        else:
            setattr(weighting, names[k], v)


def soft_objectives(data: Sequence[TuningFrames], sample_rate: int, beta: Optional[Tensor],
                    ear_distance: Tensor, log_low: Tensor, log_high: Tensor, frame_s: float,
                    c: float = 343.0, head: str = "woodworth", lam: float = 0.5,
                    lag_temperature: float = 0.05, select_temperature: float = 0.1,
                    weighting: Optional[torch.nn.Module] = None,
                    band_hz: Tuple[float, float] = (0.0, 0.0)) -> Dict[str, Tensor]:
    """The four weighted objectives of the soft pipeline, differentiable in ``beta``
    ``(B,)``, ``ear_distance``, ``log_low`` and ``log_high`` (scalars); with a
    noise-aware ``weighting`` instead of ``beta`` (None), in the tensors
    :func:`set_noise_options` put into it.

    The lag range is the hard pipeline's for the current ``D``, the frequency band
    ``band_hz`` its ``(min_freq_hz, max_freq_hz)``.
    """
    k = max_lag(float(ear_distance.detach()), sample_rate, c)
    f1s, mses = [], []
    for d in data:
        bins = d.spectra.size(-1)
        basis = lag_basis(2 * (bins - 1), k, d.spectra.dtype,
                          frequency_band(2 * (bins - 1), sample_rate, *band_hz))
        if weighting is not None:
            corr = noise_correlations(d, weighting, basis)
        else:
            corr = gcc_from_spectra(d.spectra, basis, "phat_beta", beta=beta)
        tau = soft_peak_lag(corr, lag_temperature) / sample_rate
        az = azimuth_from_itd(tau, ear_distance, c, head)
        sq = (az - d.truth).square()
        log_r = torch.log(d.ratio)
        g = soft_select_frames(log_r, log_low, log_high, select_temperature)
        s = soft_scores(g, d.speech, sq)
        f1s.append(s["f1"])
        mses.append(s["mse"])
    f1 = torch.stack(f1s)
    mse = torch.stack(mses)
    weights = torch.tensor([d.weight for d in data], dtype=torch.float64)
    return weighted_objectives(f1, mse, torch.zeros_like(f1, dtype=torch.bool), weights,
                               frame_s, lam)


@dataclass
class GradientResult:
    best_params: Params
    best_value: float
    start_value: float
    n_steps: int
    n_evaluated: int  # full-dataset evaluations: gradient steps plus hard checks
    wall_s: float
    history: List[Tuple[int, float]] = field(default_factory=list)  # (evaluations, best hard)


def _logit(p: float) -> float:
    p = min(max(p, 1e-3), 1 - 1e-3)
    return math.log(p / (1 - p))


def initial_beta(params: Params, n_bands: int) -> List[float]:
    """Band exponents to start from: the config's own, else those of its weighting
    (``cc`` 0, ``phat`` and the rest 1), kept just inside ``(0, 1)`` for the sigmoid."""
    if params.timing == "phat_beta":
        beta = list(params.phat_beta)
        if len(beta) != n_bands:
            idx = [min(len(beta) - 1, i * len(beta) // n_bands) for i in range(n_bands)]
            beta = [beta[i] for i in idx]
        return beta
    return [0.05 if params.timing == "cc" else 0.95] * n_bands


def gradient_tune(recordings: Sequence[Recording], params: Params = Params(),
                  objective: str = "joint_reg", steps: int = 300, lr: float = 0.05,
                  n_bands: int = 16, lam: float = 0.5, eval_every: int = 25,
                  tune_ear_distance: bool = True, lag_temperature: float = 0.05,
                  select_temperature: float = 0.1, progress: bool = True,
                  validation: Optional[Sequence[Recording]] = None,
                  patience: Optional[int] = None) -> GradientResult:
    """Tune the band exponents, ``D`` and the thresholds of ``params`` by gradient
    descent on the soft ``objective``; voice, frame and step stay those of ``params``.
    A noise-aware timing (:data:`NOISE_TUNABLE`) keeps its weighting and has its
    continuous options tuned instead of band exponents.

    Returns the parameters with the best hard objective among the start and the
    checkpoints, as ``torchdoa evaluate`` scores them: on ``validation`` when given
    (early stopping on recordings the descent never sees; the values returned are
    theirs), else on ``recordings``. With ``patience``, the descent stops after that
    many checkpoints without a better value.
    """
    if not recordings:
        raise ValueError("no recordings to tune on (is the split empty?)")
    if params.voice == "po_literal":
        raise ValueError("gradient tuning needs a ratio per frame: po_literal is not supported")
    t0 = time.perf_counter()
    fs = recordings[0].sample_rate
    data = tuning_frames(recordings, params)
    noisy = params.timing in NOISE_TUNABLE
    weighting = None
    if noisy:
        # One module built as the pipeline builds it; its tensors are replaced each step.
        geometry = geometry_of(params, fs)
        cls = get_weighting(params.timing)
        weighting = cls(geometry, **method_options(cls, params))
        hop_s = geometry.hop / float(fs)
        noise_theta = {k: torch.tensor(math.log(float(getattr(params, k))) if kind == "positive"
                                       else _logit(float(getattr(params, k))),
                                       dtype=torch.float64, requires_grad=True)
                       for k, kind in NOISE_TUNABLE[params.timing].items()}
        theta = None
        shape_params = list(noise_theta.values())
    else:
        theta = torch.tensor([_logit(b) for b in initial_beta(params, n_bands)], requires_grad=True)
        shape_params = [theta]
    ear = torch.tensor(float(params.ear_distance_m), requires_grad=tune_ear_distance)
    log_low = torch.tensor(math.log(params.low) if params.low > 0 else -5.0, requires_grad=True)
    log_high = torch.tensor(math.log(params.high), requires_grad=True)
    opt = torch.optim.Adam([{"params": [*shape_params, log_low, log_high], "lr": lr},
                            {"params": [ear], "lr": lr * 1e-3}])

    def current() -> Params:
        common = {"ear_distance_m": float(ear.detach()), "low": math.exp(float(log_low.detach())),
                  "high": math.exp(float(log_high.detach()))}
        if noisy:
            values = noise_option_values(noise_theta, params.timing)
            return params.replace(**{k: float(v.detach()) for k, v in values.items()}, **common)
        beta = torch.sigmoid(theta).detach().tolist()
        return params.replace(timing="phat_beta", phat_beta=tuple(beta), **common)

    scored = list(validation) if validation else list(recordings)

    def hard(p: Params) -> float:
        if not 0 < p.low < p.high:
            return math.inf
        return Pipeline(p, fs).evaluate(scored, lam).objectives[objective]

    start_value = Pipeline(params, fs).evaluate(scored, lam).objectives[objective]
    stale = step = 0
    best_params, best_value = params, start_value
    evaluations = 1
    history = [(evaluations, best_value)]
    bar = tqdm(total=steps, desc=f"gradient: {objective}", unit="step", disable=not progress)
    for step in range(1, steps + 1):
        opt.zero_grad()
        if noisy:
            set_noise_options(weighting, noise_option_values(noise_theta, params.timing), hop_s)
        obj = soft_objectives(data, fs, None if noisy else torch.sigmoid(theta), ear, log_low,
                              log_high, params.frame_s, params.c, params.head, lam,
                              lag_temperature, select_temperature, weighting,
                              (params.min_freq_hz, params.max_freq_hz))[objective]
        obj.backward()
        opt.step()
        with torch.no_grad():
            ear.clamp_(0.05, 0.5)
        evaluations += 1
        if step % eval_every == 0 or step == steps:
            p = current()
            value = hard(p)
            evaluations += 1
            if value < best_value:
                best_params, best_value, stale = p, value, 0
            else:
                stale += 1
            bar.set_postfix(soft=f"{float(obj.detach()):.4f}", hard=f"{value:.4f}", best=f"{best_value:.4f}")
        history.append((evaluations, best_value))
        bar.update(1)
        if patience is not None and stale >= patience:
            break
    bar.close()
    return GradientResult(best_params, best_value, start_value, step, evaluations,
                          time.perf_counter() - t0, history)


def early_stopping_split(indices: Sequence[int]) -> Tuple[List[int], List[int]]:
    """A fold's training recordings split for :func:`gradient_tune`: every third (the
    3rd, 6th, ...; the last one when there are fewer than three) scores the checkpoints
    (early stopping), the others are descended on. Needs two recordings."""
    idx = list(indices)
    if len(idx) < 2:
        raise ValueError("gradient tuning with validation needs at least 2 training recordings")
    val = idx[2::3] or idx[-1:]
    return [i for i in idx if i not in val], val
