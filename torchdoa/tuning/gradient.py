"""Gradient tuning of the soft pipeline.

:func:`gradient_tune` makes the whole pipeline soft: the GCC of the learnable
``phat_beta`` weighting (one exponent per frequency band, between ``cc`` at 0 and
``phat`` at 1), the soft-argmax ITD, the Woodworth azimuth of the ear distance ``D``,
the sigmoid selection ``low < r < high`` (on ``log r``), and soft F1 and MSE in the
weighted objectives of Eq. 13 to 16. ``torch.optim.Adam`` tunes the band exponents,
``D`` and the thresholds; every ``eval_every`` steps the hard pipeline
(:class:`torchdoa.core.pipeline.Pipeline`, the very one ``torchdoa evaluate`` runs)
scores the current parameters, and the best hard value is the result.
"""
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..core.pipeline import Pipeline
from ..functional.framing import frame_signal, frame_times
from ..functional.head import azimuth_from_itd
from ..functional.itd import frame_spectra, gcc_from_spectra, lag_basis, max_lag, soft_peak_lag
from ..functional.metrics import frontal_azimuth, soft_scores, weighted_objectives
from ..functional.voice import soft_select_frames
from ..io.config import Params
from ..io.dataset import Recording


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
                                float(rec.weight)))
    return out


def soft_objectives(data: Sequence[TuningFrames], sample_rate: int, beta: Tensor,
                    ear_distance: Tensor, log_low: Tensor, log_high: Tensor, frame_s: float,
                    c: float = 343.0, head: str = "woodworth", lam: float = 0.5,
                    lag_temperature: float = 0.05,
                    select_temperature: float = 0.1) -> Dict[str, Tensor]:
    """The four weighted objectives of the soft pipeline, differentiable in ``beta``
    ``(B,)``, ``ear_distance``, ``log_low`` and ``log_high`` (scalars).

    The lag range is the hard pipeline's for the current ``D``.
    """
    k = max_lag(float(ear_distance.detach()), sample_rate, c)
    f1s, mses = [], []
    for d in data:
        bins = d.spectra.size(-1)
        basis = lag_basis(2 * (bins - 1), k, d.spectra.dtype)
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
    theta = torch.tensor([_logit(b) for b in initial_beta(params, n_bands)], requires_grad=True)
    ear = torch.tensor(float(params.ear_distance_m), requires_grad=tune_ear_distance)
    log_low = torch.tensor(math.log(params.low) if params.low > 0 else -5.0, requires_grad=True)
    log_high = torch.tensor(math.log(params.high), requires_grad=True)
    opt = torch.optim.Adam([{"params": [theta, log_low, log_high], "lr": lr},
                            {"params": [ear], "lr": lr * 1e-3}])

    def current() -> Params:
        beta = torch.sigmoid(theta).detach().tolist()
        return params.replace(timing="phat_beta", phat_beta=tuple(beta),
                              ear_distance_m=float(ear.detach()),
                              low=math.exp(float(log_low.detach())),
                              high=math.exp(float(log_high.detach())))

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
        obj = soft_objectives(data, fs, torch.sigmoid(theta), ear, log_low, log_high,
                              params.frame_s, params.c, params.head, lam, lag_temperature,
                              select_temperature)[objective]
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
