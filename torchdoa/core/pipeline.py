"""The whole pipeline on recordings: estimate a track, evaluate a split, calibrate D."""
import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from ..functional.framing import frame_geometry, frame_signal, frame_times, history_frames
from ..functional.head import azimuth_from_itd, fit_ear_distance
from ..functional.itd import max_lag
from ..functional.metrics import frame_counts, label_frames, scores, weighted_objectives
from ..functional.voice import HISTORY_VOICES, mono_mix, select_frames, srmr_spectral_kernels
from ..io.config import Params
from ..io.dataset import Recording
from ..selectors.learned import FrameSelector, load_selector
from ..selectors.silero import silero_ratio
from .features import feature_kernels, frame_features

TRACK_HEADER = ["time_s", "itd_s", "azimuth_deg", "ratio", "good"]


@dataclass
class Track:
    """Per-frame output of the pipeline, each ``(frames,)``."""

    times: Tensor
    itd: Tensor
    azimuth: Tensor
    ratio: Tensor
    good: Tensor

    def __len__(self) -> int:
        return int(self.times.numel())

    def write_csv(self, path_or_file) -> None:
        """CSV with header ``time_s,itd_s,azimuth_deg,ratio,good`` (a path or a text file)."""
        if hasattr(path_or_file, "write"):
            self._write(path_or_file)
        else:
            with open(path_or_file, "w", newline="") as fh:
                self._write(fh)

    def _write(self, fh) -> None:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(TRACK_HEADER)
        deg = torch.rad2deg(self.azimuth.double())
        for t, i, a, r, g in zip(self.times.tolist(), self.itd.tolist(), deg.tolist(),
                                 self.ratio.tolist(), self.good.tolist(), strict=True):
            writer.writerow([f"{t:.6f}", f"{i:.9g}", f"{a:.6f}", f"{r:.9g}", int(g)])


@dataclass
class RecordingResult:
    id: str
    weight: float
    precision: float
    recall: float
    f1: float
    mse: float
    mae_deg: float
    n_frames: int
    n_speech: int
    n_good: int
    failed: bool


@dataclass
class Evaluation:
    recordings: List[RecordingResult]
    objectives: Dict[str, float]
    params: Params
    tracks: List[Track] = field(default_factory=list, repr=False)

    def to_json(self) -> Dict:
        keys = ("id", "f1", "precision", "recall", "mse", "mae_deg", "n_frames", "n_speech",
                "n_good")
        return {
            "recordings": [{k: _json_number(getattr(r, k)) for k in keys} for r in self.recordings],
            "objectives": {k: _json_number(v) for k, v in self.objectives.items()},
        }

    def table(self) -> str:
        """A readable table per recording plus the objectives."""
        lines = [f"{'id':<8}{'weight':>7}{'n_frames':>9}{'n_speech':>9}{'n_good':>7}"
                 f"{'precision':>10}{'recall':>8}{'f1':>7}{'mse':>9}{'mae_deg':>9}"]
        for r in self.recordings:
            lines.append(f"{r.id:<8}{r.weight:>7g}{r.n_frames:>9}{r.n_speech:>9}{r.n_good:>7}"
                         f"{r.precision:>10.3f}{r.recall:>8.3f}{r.f1:>7.3f}{r.mse:>9.4f}"
                         f"{r.mae_deg:>9.2f}" + ("  FAILED" if r.failed else ""))
        lines.append("")
        for k, v in self.objectives.items():
            lines.append(f"{k:<16}{v:>10.5f}")
        return "\n".join(lines)


def _json_number(v):
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


class Pipeline:
    """The DOA pipeline for one parameter set at one sample rate.

    Holds the frame geometry and the fixed matrices of that frame length; every
    computation is a call into :mod:`torchdoa.features`, :mod:`torchdoa.head`,
    :mod:`torchdoa.voice` and :mod:`torchdoa.metrics`.
    """

    def __init__(self, params: Params = Params(), sample_rate: int = 16000,
                 dtype: torch.dtype = torch.float32, selector: Optional[FrameSelector] = None):
        self.params = params
        self.sample_rate = sample_rate
        self.dtype = dtype
        self.frame_length, self.hop = frame_geometry(params.frame_s, params.step, sample_rate)
        self.max_lag = max_lag(params.ear_distance_m, sample_rate, params.c)
        if self.frame_length <= self.max_lag:
            raise ValueError(f"frame of {self.frame_length} samples is not longer than the lag "
                             f"range K = {self.max_lag}")
        self.basis, self.srmr_kernels = feature_kernels(self.frame_length, sample_rate,
                                                        self.max_lag, dtype)
        self.history_length = history_length(params, sample_rate)
        self.history_kernels = (srmr_spectral_kernels(self.history_length, sample_rate, dtype)
                                if params.voice in HISTORY_VOICES else None)
        self.selector: Optional[List[Tensor]] = None
        if params.voice == "learned":
            sel = selector if selector is not None else load_selector(params.selector_model)
            self.selector = [w.detach().to(dtype) for w in sel.weight_list()]
        self.beta = (torch.tensor(params.phat_beta, dtype=dtype)
                     if params.timing == "phat_beta" else None)

    def features(self, audio: Tensor) -> Tuple[Tensor, Tensor]:
        """``(..., 2, time) -> (..., frames)`` ITD in seconds and ratio."""
        audio = audio.to(self.dtype)
        frames = frame_signal(audio, self.frame_length, self.hop)
        p = self.params
        history = None
        if p.voice in HISTORY_VOICES:
            history = history_frames(mono_mix(audio), self.frame_length, self.hop,
                                     self.history_length)
        tau, ratio = frame_features(frames, self.sample_rate, self.max_lag, p.timing, p.voice,
                                    self.basis, self.srmr_kernels, p.scot_width,
                                    history=history, history_kernels=self.history_kernels,
                                    beta=self.beta, selector=self.selector)
        if p.voice == "silero":
            if audio.dim() != 2:
                raise ValueError("the silero selector takes one (2, time) recording at a time")
            ratio = silero_ratio(audio, self.sample_rate, self.frame_length,
                                 self.hop).to(ratio.dtype)
        return tau, ratio

    def estimate(self, audio: Tensor) -> Track:
        """The per-frame track of a ``(2, time)`` recording."""
        if audio.dim() != 2:
            raise ValueError(f"expected audio shaped (2, time), got {list(audio.shape)}")
        tau, ratio = self.features(audio)
        p = self.params
        az = azimuth_from_itd(tau, p.ear_distance_m, p.c, p.head)
        good = select_frames(ratio, p.low, p.high)
        times = frame_times(tau.size(-1), self.frame_length, self.hop, self.sample_rate)
        return Track(times, tau, az, ratio, good)

    def evaluate(self, recordings: Sequence[Recording], lam: float = 0.5) -> Evaluation:
        """Metrics of METHOD.md per recording and the four weighted objectives."""
        if not recordings:
            raise ValueError("no recordings to evaluate (is the split empty?)")
        results, tracks = [], []
        for rec in recordings:
            if rec.sample_rate != self.sample_rate:
                raise ValueError(f"{rec.id}: sample rate {rec.sample_rate} Hz, pipeline "
                                 f"expects {self.sample_rate} Hz")
            track = self.estimate(rec.audio)
            tracks.append(track)
            results.append(score_track(track, rec))
        objectives = objectives_of(results, self.params.frame_s, lam)
        return Evaluation(results, objectives, self.params, tracks)


def history_length(params: Params, sample_rate: int) -> int:
    """Samples of the causal selectors' window: ``history_s``, at least one frame."""
    frame_length, _ = frame_geometry(params.frame_s, params.step, sample_rate)
    return max(frame_length, int(round(params.history_s * sample_rate)))


def score_track(track: Track, rec: Recording) -> RecordingResult:
    """Per-recording metrics of a track against the recording's labels."""
    lab = rec.labels
    speech, truth = label_frames(track.times, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                                 lab.azimuth_end_deg)
    error = track.azimuth.to(torch.float64) - truth
    counts = frame_counts(track.good, speech, error)
    s = scores(counts["n_good"], counts["n_speech"], counts["tp"], counts["sse"])
    tp = int(counts["tp"])
    mae = math.degrees(float(counts["sae"]) / tp) if tp else math.inf
    return RecordingResult(rec.id, rec.weight, float(s["precision"]), float(s["recall"]),
                           float(s["f1"]), float(s["mse"]), mae, len(track),
                           int(counts["n_speech"]), int(counts["n_good"]), bool(s["failed"]))


def objectives_of(results: Sequence[RecordingResult], frame_s: float,
                  lam: float = 0.5) -> Dict[str, float]:
    f1 = torch.tensor([r.f1 for r in results], dtype=torch.float64)
    mse = torch.tensor([r.mse for r in results], dtype=torch.float64)
    failed = torch.tensor([r.failed for r in results])
    weights = torch.tensor([r.weight for r in results], dtype=torch.float64)
    obj = weighted_objectives(f1, mse, failed, weights, frame_s, lam)
    return {k: float(v) for k, v in obj.items()}


@dataclass
class Calibration:
    ear_distance_m: float
    std_m: float
    n_frames: int
    n_rows: int
    ci95_m: Tuple[float, float] = (math.nan, math.nan)


def calibrate_ear_distance(recordings: Sequence[Recording], params: Params = Params(),
                           max_distance_m: float = 0.4, n_boot: int = 200,
                           seed: int = 0) -> Calibration:
    """Fit the ear distance to the ITDs of labelled speech frames (the paper's Sec. 1.2).

    ITDs are measured with ``params.timing`` over the lag range of
    ``max_distance_m`` (so a head wider than the nominal one is not clipped), on the
    speech frames of every recording; :func:`torchdoa.head.fit_ear_distance` gives a
    robust fit and a bootstrap over label rows (turns, whose frames share one
    reflection pattern) gives its standard deviation and 95 % interval.
    """
    if not recordings:
        raise ValueError("no recordings to calibrate on (is the split empty?)")
    wide = params.replace(ear_distance_m=max_distance_m)
    taus, azs, groups = [], [], []
    offset = 0
    for rec in recordings:
        pipe = Pipeline(wide, rec.sample_rate)
        tau, _ = pipe.features(rec.audio)
        times = frame_times(tau.numel(), pipe.frame_length, pipe.hop, rec.sample_rate)
        lab = rec.labels
        speech, truth = label_frames(times, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                                     lab.azimuth_end_deg)
        row = torch.searchsorted(lab.start_s.contiguous(), times.double(), right=True) - 1
        taus.append(tau[speech].double())
        azs.append(truth[speech])
        groups.append(row[speech] + offset)
        offset += len(lab)
    tau = torch.cat(taus)
    az = torch.cat(azs)
    group = torch.cat(groups)
    d = fit_ear_distance(tau, az, params.c, params.head)
    uniq = torch.unique(group)
    rng = np.random.default_rng(seed)
    boots = []
    members = [torch.nonzero(group == g).flatten() for g in uniq.tolist()]
    for _ in range(n_boot):
        pick = rng.integers(0, len(members), len(members))
        idx = torch.cat([members[i] for i in pick])
        try:
            boots.append(fit_ear_distance(tau[idx], az[idx], params.c, params.head))
        except ValueError:
            continue
    arr = np.array(boots) if boots else np.array([math.nan])
    return Calibration(d, float(arr.std(ddof=1)) if len(arr) > 1 else math.nan, int(tau.numel()),
                       len(members), (float(np.percentile(arr, 2.5)),
                                      float(np.percentile(arr, 97.5))))


def load_track_csv(path: Union[str, Path]) -> Dict[str, np.ndarray]:
    """Read a track CSV written by :meth:`Track.write_csv`."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {k: np.atleast_1d(data[k]) for k in TRACK_HEADER}


__all__ = ["Pipeline", "Track", "history_length", "Evaluation", "RecordingResult", "calibrate_ear_distance",
           "Calibration", "score_track", "objectives_of", "load_track_csv"]
