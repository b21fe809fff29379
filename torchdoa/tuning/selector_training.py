"""Training the learned frame selector: each frame is labelled good when it is a speech
frame whose azimuth error is within a tolerance, on features the pipeline computes
anyway (:mod:`torchdoa.selectors.learned`).
"""
import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..core.frame_model import FrameModel, geometry_of
from ..functional.framing import frame_signal, frame_times
from ..functional.head import azimuth_from_itd
from ..functional.metrics import frontal_azimuth
from ..functional.voice import onset_ratio
from ..io.config import Params
from ..io.dataset import Recording
from ..selectors.learned import N_RAW, FrameSelector, selector_features


@dataclass
class SelectorData:
    """Training frames of the learned selector: features ``(N, 14)``, targets ``(N,)``
    (1 when the frame is speech and its azimuth within the tolerance), the recording
    index ``(N,)`` (for leave-one-recording-out folds) and the frame size of each row."""

    features: Tensor
    targets: Tensor
    recording: Tensor
    frame_s: Tensor


def recording_selector_frames(rec: Recording, params: Params,
                              weighting: Optional[torch.nn.Module] = None) -> Dict[str, Tensor]:
    """One recording's selector features with the ITD, speech flags and azimuth error
    of each frame of ``params``' framing (its voice is ignored): ``features (frames,
    14)``, ``error`` (rad), ``speech``, ``times``, ``azimuth``, ``confidence`` (the
    timing's peak confidence, the track's column) ``(frames,)``.
    ``weighting``: the model of a timing method that takes one (e.g. a fold's)."""
    fs = rec.sample_rate
    # The learned selector's rows: its 13 raw features and the frame power.
    model = FrameModel(geometry_of(params, fs), [params.timing], ["learned"], params,
                       {params.timing: weighting} if weighting is not None else None)
    audio = rec.audio.to(torch.float32)
    frames = frame_signal(audio, model.frame_length, model.hop)
    with torch.no_grad():
        tau, rows, confidence = model.features(frames, model.history(audio))
    feats = selector_features(rows[0][:, :N_RAW], onset_ratio(rows[0][:, N_RAW]))
    times = frame_times(frames.size(0), model.frame_length, model.hop, fs)
    speech, truth = rec.labels.frames(times)
    az = azimuth_from_itd(tau[0], params.ear_distance_m, params.c, params.head)
    return {"features": feats, "error": (az.double() - frontal_azimuth(truth)), "speech": speech,
            "times": times, "azimuth": az, "confidence": confidence[0]}


def selector_dataset(recordings: Sequence[Recording], params: Params,
                     frame_sizes: Sequence[float], tolerance_deg: float = 10.0,
                     progress: bool = False) -> SelectorData:
    """Features and targets of every frame of every recording at every frame size."""
    feats, targets, recs, sizes = [], [], [], []
    tol = math.radians(tolerance_deg)
    jobs = [(i, f) for f in frame_sizes for i in range(len(recordings))]
    for i, frame_s in tqdm(jobs, desc="selector features", disable=not progress):
        d = recording_selector_frames(recordings[i], params.replace(frame_s=frame_s))
        feats.append(d["features"])
        targets.append((d["speech"] & (d["error"].abs() <= tol)).float())
        recs.append(torch.full((d["features"].size(0),), i, dtype=torch.int64))
        sizes.append(torch.full((d["features"].size(0),), frame_s))
    return SelectorData(torch.cat(feats), torch.cat(targets), torch.cat(recs), torch.cat(sizes))


def train_selector(features: Tensor, targets: Tensor, hidden: int = 48, epochs: int = 400,
                   lr: float = 1e-2, weight_decay: float = 1e-4, seed: int = 0,
                   sample_weight: Optional[Tensor] = None, sample_rate: int = 0) -> FrameSelector:
    """Fit a :class:`FrameSelector` by full-batch Adam on the binary cross-entropy;
    ``sample_rate`` (Hz) is the training audio's, which the selector then checks.

    Args:
        features: ``(N, 14)``; targets: ``(N,)`` in ``{0, 1}``; sample_weight: ``(N,)``.
    """
    if features.dim() != 2 or features.size(0) != targets.numel():
        raise ValueError(f"expected features (N, F) and targets (N,), got "
                         f"{list(features.shape)} and {list(targets.shape)}")
    if features.size(0) == 0:
        raise ValueError("no frames to train the selector on")
    gen = torch.Generator().manual_seed(seed)
    sel = FrameSelector(features.size(1), hidden, sample_rate)
    with torch.no_grad():
        for p in sel.net.parameters():
            if p.dim() == 2:
                bound = 1.0 / math.sqrt(p.size(1))
                p.copy_(torch.empty_like(p).uniform_(-bound, bound, generator=gen))
            else:
                p.zero_()
        sel.mean.copy_(features.mean(0))
        sel.std.copy_(features.std(0).clamp(min=1e-6))
    opt = torch.optim.Adam(sel.net.parameters(), lr=lr, weight_decay=weight_decay)
    x = features.float()
    y = targets.float()
    w = None if sample_weight is None else sample_weight.float()
    for _ in range(epochs):
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(sel.logits(x), y, weight=w)
        loss.backward()
        opt.step()
    sel.eval()
    return sel
