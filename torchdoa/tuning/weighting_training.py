"""Training the learned band weighting of GCC-PHAT (``learned_phat``) end to end.

The training frames are the labelled speech frames of the recordings as they are, and
of **mixtures**: each recording with an excerpt of the other recordings' noise (the
audio outside every speech row, widened by a margin: fan, room, foley, robot motion)
added at chosen SNRs. Every frame is run as the stream would run it: consecutive
frames, the causal noise estimate (:class:`~torchdoa.weightings.noise.NoiseAware`)
carried from the recording's start, so the features a frame is trained on are the ones
it has at inference.

Of each frame the training keeps the band features and the band partial correlations
(:mod:`torchdoa.functional.tf_weighting`): the weighted correlation of a frame is then
one ``(B,) @ (B, 2K + 1)`` product. The loss is the frame's DOA likelihood: the
cross-entropy of ``p = softmax(c / (T max|c|))`` over the integer lags ``j`` against
the target ``q_j`` proportional to ``exp(-(theta_j - theta)^2 / (2 s^2))``
(``theta_j`` the lags' azimuths under the head model, ``theta`` the label, ``s`` a few
degrees), each frame weighted by its recording's sigma. The expected squared error
``sum_j p_j (theta_j - theta)^2`` would be the more literal DOA error, but its gradient
vanishes on a frame confidently locked onto the noise, the very frames to learn from.
A new network weighs every band about alike, so training starts from plain PHAT; with
validation frames the network of the lowest validation loss is kept (early stopping).
"""
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..core.frame_model import correlation_basis, geometry_of
from ..functional.framing import frame_signal, frame_times
from ..functional.head import azimuth_from_itd
from ..functional.itd import frame_spectra, peak_lag
from ..functional.metrics import frontal_azimuth
from ..functional.tf_weighting import (
    BANDS,
    band_features,
    band_index,
    band_inverse_snr,
    band_partials,
    floored_weights,
)
from ..io.config import Params
from ..io.dataset import Recording
from ..weightings.learned_phat import START_BIAS, BandWeightNet
from ..weightings.noise import NoiseAware
from .gradient import early_stopping_split

BLOCK = 96  # frames per block: the partials of a block of 0.55 s frames stay near 100 MB
NOISE_MARGIN_S = 0.25
SNRS_DB = (0.0, 10.0)


@dataclass
class WeightingFrames:
    """Training frames: ``features (N, B, F)``, ``partials (N, B, 2K + 1)``, the true
    azimuth ``truth (N,)`` (rad, folded to the front), the source recording's index
    ``recording (N,)`` and sigma ``weight (N,)``, and ``lag_azimuth (2K + 1,)`` (rad)."""

    features: Tensor
    partials: Tensor
    truth: Tensor
    recording: Tensor
    weight: Tensor
    lag_azimuth: Tensor

    def __len__(self) -> int:
        return int(self.truth.numel())

    def subset(self, keep: Tensor) -> "WeightingFrames":
        """The frames where ``keep`` ``(N,)`` is true."""
        return WeightingFrames(self.features[keep], self.partials[keep], self.truth[keep],
                               self.recording[keep], self.weight[keep], self.lag_azimuth)

    @staticmethod
    def cat(parts: Sequence["WeightingFrames"]) -> "WeightingFrames":
        return WeightingFrames(*(torch.cat([getattr(p, k) for p in parts]) for k in
                                 ("features", "partials", "truth", "recording", "weight")),
                               parts[0].lag_azimuth)


def noise_only(rec: Recording, margin_s: float = NOISE_MARGIN_S) -> Tensor:
    """``(2, n)``: the samples of ``rec`` at least ``margin_s`` from every speech row
    (its reverberant tail included), concatenated."""
    n = rec.audio.size(-1)
    t = torch.arange(n, dtype=torch.float64) / rec.sample_rate
    speech = torch.zeros(n, dtype=torch.bool)
    for start, end in zip(rec.labels.start_s.tolist(), rec.labels.end_s.tolist(), strict=True):
        speech |= (t >= start - margin_s) & (t <= end + margin_s)
    return rec.audio[:, ~speech]


def speech_power(rec: Recording) -> float:
    """Mean power per channel over the labelled speech samples."""
    speech, _ = rec.labels.frames(torch.arange(rec.audio.size(-1), dtype=torch.float64)
                                  / rec.sample_rate)
    if not bool(speech.any()):
        raise ValueError(f"{rec.id}: no labelled speech to set an SNR against")
    return float(rec.audio[:, speech].double().pow(2).mean())


def mix_noise(rec: Recording, bank: Tensor, snr_db: float, generator: torch.Generator) -> Tensor:
    """``rec``'s audio plus a random excerpt of ``bank`` ``(2, m)`` (repeated when
    shorter), scaled to ``snr_db`` below the recording's speech power: ``(2, time)``."""
    n = rec.audio.size(-1)
    if bank.size(-1) < rec.sample_rate:
        raise ValueError(f"need at least 1 s of noise to mix, got {bank.size(-1)} samples")
    reps = -(-n // bank.size(-1)) + 1
    tiled = bank.repeat(1, reps)
    start = int(torch.randint(0, bank.size(-1), (1,), generator=generator))
    excerpt = tiled[:, start:start + n].double()
    gain = math.sqrt(speech_power(rec) / (float(excerpt.pow(2).mean()) * 10 ** (snr_db / 10)))
    return (rec.audio.double() + gain * excerpt).to(rec.audio.dtype)


def lag_azimuths(params: Params, sample_rate: int) -> Tensor:
    """``(2K + 1,)`` the azimuth (rad) of each integer lag under ``params``' head model."""
    k = geometry_of(params, sample_rate).max_lag
    lags = torch.arange(-k, k + 1, dtype=torch.float64) / sample_rate
    return azimuth_from_itd(lags, params.ear_distance_m, params.c, params.head)


def recording_weighting_frames(audio: Tensor, rec: Recording, params: Params,
                               bands: int = BANDS) -> Dict[str, Tensor]:
    """The labelled speech frames of ``audio`` ``(2, time)`` (``rec``'s labels) under
    ``params``' framing and noise options: ``features (n, B, F)``, ``partials
    (n, B, 2K + 1)`` and ``truth (n,)``, the noise estimate carried over every frame."""
    fs = rec.sample_rate
    geometry = geometry_of(params, fs)
    noise = NoiseAware(geometry, params.noise_tc_s, params.noise_window_s, params.noise_margin)
    frames = frame_signal(audio.to(torch.float32), geometry.frame_length, geometry.hop)
    times = frame_times(frames.size(0), geometry.frame_length, geometry.hop, fs)
    speech, truth = rec.labels.frames(times)
    basis = correlation_basis(geometry, params, torch.float64).float()
    index = band_index(geometry.frame_length + 1, bands)
    state = torch.zeros(noise.state_width())
    feats, partials = [], []
    with torch.no_grad():
        for at in range(0, frames.size(0), BLOCK):
            block = frames[at:at + BLOCK]
            spectra = frame_spectra(block)
            estimate, carried = noise.estimate(block, spectra, state)
            state = carried[-1]
            keep = speech[at:at + BLOCK]
            if bool(keep.any()):
                feats.append(band_features(spectra[keep], estimate[keep], index, bands))
                partials.append(band_partials(spectra[keep], index, bands, basis))
    k = 2 * geometry.max_lag + 1
    return {"features": torch.cat(feats) if feats else torch.zeros(0, bands, 9),
            "partials": torch.cat(partials) if partials else torch.zeros(0, bands, k),
            "truth": frontal_azimuth(truth[speech])}


def weighting_dataset(recordings: Sequence[Recording], params: Params,
                      frame_sizes: Sequence[float], snrs_db: Sequence[float] = SNRS_DB,
                      step: float = 0.25, seed: int = 0, bands: int = BANDS,
                      progress: bool = False) -> WeightingFrames:
    """Training frames of every recording as it is and mixed with the others' noise at
    each of ``snrs_db``, at every frame size (hop ``step`` of the frame; the noise
    options are ``params``')."""
    if not recordings:
        raise ValueError("no recordings to train the weighting on")
    fs = recordings[0].sample_rate
    gen = torch.Generator().manual_seed(seed)
    banks = [noise_only(r) for r in recordings] if snrs_db else []
    parts: List[WeightingFrames] = []
    jobs = [(i, f, s) for i in range(len(recordings)) for f in frame_sizes
            for s in [None, *snrs_db]]
    lag_az = lag_azimuths(params, fs).float()
    for i, frame_s, snr in tqdm(jobs, desc="weighting frames", disable=not progress):
        rec = recordings[i]
        if snr is None:
            audio = rec.audio
        else:
            others = [b for j, b in enumerate(banks) if j != i] or banks
            audio = mix_noise(rec, torch.cat(others, -1), snr, gen)
        d = recording_weighting_frames(audio, rec, params.replace(frame_s=frame_s, step=step),
                                       bands)
        n = d["truth"].numel()
        parts.append(WeightingFrames(d["features"], d["partials"], d["truth"].float(),
                                     torch.full((n,), i, dtype=torch.int64),
                                     torch.full((n,), float(rec.weight)), lag_az))
    return WeightingFrames.cat(parts)


def frame_correlations(net: Optional[BandWeightNet], data: WeightingFrames,
                       band_floor: float = 0.0, floor_snr: float = 0.0) -> Tensor:
    """``(N, 2K + 1)`` each frame's weighted correlation (``net`` None: plain PHAT), the
    network's band weights lifted by ``band_floor`` (scaled by ``floor_snr``) as
    ``learned_phat`` lifts them."""
    if net is None:
        return data.partials.sum(-2)
    w = band_weights_floored(net, data.features, band_floor, floor_snr)
    return (w.unsqueeze(-2) @ data.partials).squeeze(-2)


def band_weights_floored(net: BandWeightNet, features: Tensor, band_floor: float = 0.0,
                         floor_snr: float = 0.0) -> Tensor:
    """``(..., B, F)`` features -> ``(..., B)``: the network's band weights under
    ``learned_phat``'s floor ``band_floor`` and ``band_floor_snr``
    (:func:`~torchdoa.functional.tf_weighting.floored_weights`)."""
    return floored_weights(net(features), band_floor, band_inverse_snr(features), floor_snr)


def frame_losses(net: Optional[BandWeightNet], data: WeightingFrames,
                 temperature: float = 0.05, spread_deg: float = 5.0,
                 band_floor: float = 0.0, floor_snr: float = 0.0) -> Tensor:
    """``(N,)`` each frame's cross-entropy (module docstring); ``net`` None: plain PHAT's."""
    corr = frame_correlations(net, data, band_floor, floor_snr)
    scale = corr.abs().amax(-1, keepdim=True).clamp(min=1e-12)
    log_p = torch.log_softmax(corr / (temperature * scale), -1)
    err = (data.lag_azimuth.unsqueeze(0) - data.truth.unsqueeze(-1)) / math.radians(spread_deg)
    target = torch.softmax(-0.5 * err.square(), -1)
    return -(target * log_p).sum(-1)


def weighting_loss(net: Optional[BandWeightNet], data: WeightingFrames,
                   temperature: float = 0.05, spread_deg: float = 5.0,
                   band_floor: float = 0.0, phat_regret: float = 0.0,
                   floor_snr: float = 0.0) -> Tensor:
    """The sigma-weighted mean cross-entropy of ``data``'s frames (module docstring),
    plus ``phat_regret`` times each frame's excess over plain PHAT's cross-entropy,
    ``max(0, CE_net - CE_phat)``: where PHAT already finds the talker, a network that does
    worse pays twice, so it learns to leave those frames to PHAT's weights (issue 15's
    "no recording worse than plain PHAT")."""
    per_frame = frame_losses(net, data, temperature, spread_deg, band_floor, floor_snr)
    if phat_regret > 0.0 and net is not None:
        with torch.no_grad():
            phat = frame_losses(None, data, temperature, spread_deg)
        per_frame = per_frame + phat_regret * torch.relu(per_frame - phat)
    return (per_frame * data.weight).sum() / data.weight.sum().clamp(min=1e-12)


def frame_errors(net: Optional[BandWeightNet], data: WeightingFrames, params: Params,
                 sample_rate: int) -> Tensor:
    """``(N,)`` absolute azimuth error (rad) of each frame's refined peak, the network's
    weights under ``params.band_floor`` and ``params.band_floor_snr``."""
    with torch.no_grad():
        lag = peak_lag(frame_correlations(net, data, params.band_floor,
                                          params.band_floor_snr).double())
    az = azimuth_from_itd(lag / sample_rate, params.ear_distance_m, params.c, params.head)
    return (az - data.truth.double()).abs()


def new_network(data: WeightingFrames, hidden: int, seed: int) -> BandWeightNet:
    """A network standardised on ``data``'s features that weighs every band about alike."""
    gen = torch.Generator().manual_seed(seed)
    net = BandWeightNet(data.features.size(-1), hidden, data.features.size(1))
    flat = data.features.reshape(-1, data.features.size(-1))
    with torch.no_grad():
        for layer in net.net:
            if isinstance(layer, torch.nn.Linear):
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.uniform_(-bound, bound, generator=gen)
                layer.bias.zero_()
        net.net[-1].weight.mul_(0.1)
        net.net[-1].bias.fill_(START_BIAS)
        net.mean.copy_(flat.mean(0))
        net.std.copy_(flat.std(0).clamp(min=1e-3))
    return net


def train_weighting(data: WeightingFrames, validation: Optional[WeightingFrames] = None,
                    hidden: int = 48, steps: int = 400, batch: int = 256, lr: float = 3e-3,
                    weight_decay: float = 1e-4, temperature: float = 0.05, seed: int = 0,
                    check_every: int = 20, band_floor: float = 0.0,
                    progress: bool = False, phat_regret: float = 0.0,
                    floor_snr: float = 0.0) -> BandWeightNet:
    """Fit a :class:`BandWeightNet` by Adam on minibatches of ``data`` (module docstring);
    with ``validation`` frames, the network of the lowest validation loss (checked every
    ``check_every`` steps, the start included) is returned. ``band_floor``: the floor
    the network will run under (``learned_phat``'s option), in place during the fit, so
    it learns the weights that work with the floor rather than without it; ``floor_snr``
    its over-subtraction per band (``learned_phat``'s ``band_floor_snr``).
    ``phat_regret``: :func:`weighting_loss`'s, in the training and the validation loss."""
    if len(data) == 0:
        raise ValueError("no speech frames to train the weighting on")
    net = new_network(data, hidden, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    opt = torch.optim.Adam(net.net.parameters(), lr=lr, weight_decay=weight_decay)
    best, best_state = math.inf, None
    bar = tqdm(range(steps), desc="training the weighting", disable=not progress)
    for step in bar:
        if validation is not None and step % check_every == 0:
            with torch.no_grad():
                loss = float(weighting_loss(net, validation, temperature, band_floor=band_floor,
                                            phat_regret=phat_regret, floor_snr=floor_snr))
            if loss < best:
                best, best_state = loss, {k: v.clone() for k, v in net.state_dict().items()}
            bar.set_postfix(validation=f"{loss:.4f}")
        pick = torch.randint(0, len(data), (min(batch, len(data)),), generator=gen)
        opt.zero_grad()
        loss = weighting_loss(net, data.subset(pick), temperature, band_floor=band_floor,
                              phat_regret=phat_regret, floor_snr=floor_snr)
        loss.backward()
        opt.step()
    if validation is not None:
        with torch.no_grad():
            if float(weighting_loss(net, validation, temperature, band_floor=band_floor,
                                    phat_regret=phat_regret, floor_snr=floor_snr)) >= best:
                net.load_state_dict(best_state)
    return net.eval()


def fit_weighting(recordings: Sequence[Recording], params: Params,
                  frame_sizes: Sequence[float], snrs_db: Sequence[float] = SNRS_DB,
                  steps: int = 400, hidden: int = 48, seed: int = 0,
                  early_stopping: bool = True, extra: Sequence[Recording] = (),
                  band_floor: float = 0.0, progress: bool = False,
                  phat_regret: float = 0.0, floor_snr: float = 0.0) -> BandWeightNet:
    """A network trained on ``recordings`` (and their mixtures): with
    ``early_stopping``, every third recording's frames (:func:`early_stopping_split`)
    choose the checkpoint and the others are trained on.

    ``extra`` recordings (e.g. ``torchdoa simulate`` scenes of the same head) are
    always trained on, their noise joins the mixtures' bank, and they never choose the
    checkpoint: early stopping stays on ``recordings``, the kind the model is for.
    ``band_floor``, ``phat_regret``, ``floor_snr``: :func:`train_weighting`'s."""
    rates = sorted({r.sample_rate for r in [*recordings, *extra]})
    if len(rates) > 1:
        raise ValueError(f"the training and extra recordings must share one sample rate, got "
                         f"{', '.join(f'{r} Hz' for r in rates)}")
    data = weighting_dataset([*recordings, *extra], params, frame_sizes, snrs_db, seed=seed,
                             progress=progress)
    if not early_stopping:
        net = train_weighting(data, hidden=hidden, steps=steps, seed=seed,
                              band_floor=band_floor, progress=progress, phat_regret=phat_regret,
                              floor_snr=floor_snr)
    else:
        _, val = early_stopping_split(range(len(recordings)))
        held = torch.isin(data.recording, torch.tensor(val))
        net = train_weighting(data.subset(~held), data.subset(held), hidden=hidden, steps=steps,
                              seed=seed, band_floor=band_floor, progress=progress,
                              phat_regret=phat_regret, floor_snr=floor_snr)
    net.sample_rate = rates[0]
    return net
