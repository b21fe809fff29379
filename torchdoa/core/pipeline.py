"""The whole pipeline on recordings: estimate a track, evaluate a split, calibrate D."""
import csv
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from ..functional.framing import frame_times
from ..functional.head import azimuth_from_itd
from ..functional.metrics import (
    OBJECTIVES,
    angular_error,
    frame_counts,
    kept_turn_errors,
    objectives_from_counts,
    scores,
)
from ..functional.voice import select_frames
from ..io.columns import TRACK_HEADER
from ..io.config import Params
from ..io.dataset import Recording
from ..io.reports import json_number, load_track_csv
from ..selectors.learned import FrameSelector
from .frame_model import FrameModel, geometry_of


@dataclass
class Track:
    """Per-frame output of the pipeline, each ``(frames,)``."""

    times: Tensor
    itd: Tensor
    azimuth: Tensor
    ratio: Tensor
    good: Tensor
    confidence: Optional[Tensor] = None  # the ITD's peak_ratio; None where not computed
    # the selector's speech detector's say (bool), kept or not; None without a detector
    speech: Optional[Tensor] = None
    # more columns, each (frames,), written after the others (estimate --track's)
    extra: Dict[str, Tensor] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.times.numel())

    def write_csv(self, path_or_file) -> None:
        """CSV with header ``time_s,itd_s,azimuth_deg,ratio,good,confidence`` and the
        ``extra`` columns (a path or a text file)."""
        if hasattr(path_or_file, "write"):
            self._write(path_or_file)
        else:
            with open(path_or_file, "w", newline="") as fh:
                self._write(fh)

    def _write(self, fh) -> None:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(list(TRACK_HEADER) + list(self.extra))
        deg = torch.rad2deg(self.azimuth.double())
        conf = (self.confidence if self.confidence is not None
                else torch.full_like(self.ratio, math.nan))
        extra = list(zip(*(v.tolist() for v in self.extra.values()), strict=True)) if self.extra \
            else [()] * len(self)
        for t, i, a, r, g, c, x in zip(self.times.tolist(), self.itd.tolist(), deg.tolist(),
                                       self.ratio.tolist(), self.good.tolist(), conf.tolist(), extra,
                                       strict=True):
            writer.writerow([f"{t:.6f}", f"{i:.9g}", f"{a:.6f}", f"{r:.9g}", int(g), f"{c:.6g}"]
                            + [f"{v:.6g}" for v in x])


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
    tp: int = 0  # good speech frames
    sse: float = 0.0  # their squared azimuth error, rad^2
    n_confused: int = 0  # of them, front-back confusions


@dataclass
class Evaluation:
    recordings: List[RecordingResult]
    objectives: Dict[str, float]
    params: Params
    tracks: List[Track] = field(default_factory=list, repr=False)

    def to_json(self) -> Dict:
        keys = ("id", "f1", "precision", "recall", "mse", "mae_deg", "n_frames", "n_speech",
                "n_good", "n_confused")
        return {
            "recordings": [{k: json_number(getattr(r, k)) for k in keys} for r in self.recordings],
            "objectives": {k: json_number(v) for k, v in self.objectives.items()},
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


class Pipeline:
    """The DOA pipeline for one parameter set at one sample rate.

    Holds the frame geometry and the fixed matrices of that frame length; every
    computation is a call into :mod:`torchdoa.features`, :mod:`torchdoa.head`,
    :mod:`torchdoa.voice` and :mod:`torchdoa.metrics`.
    """

    def __init__(self, params: Params = Params(), sample_rate: int = 16000,
                 dtype: torch.dtype = torch.float32, selector: Optional[FrameSelector] = None,
                 weighting: Optional[nn.Module] = None):
        self.params = params
        self.sample_rate = sample_rate
        self.dtype = dtype
        self.model = FrameModel.from_params(params, sample_rate, selector, dtype, weighting)
        geo = self.model.geometry
        self.frame_length, self.hop = geo.frame_length, geo.hop
        self.max_lag, self.history_length = geo.max_lag, geo.history_length

    def features(self, audio: Tensor) -> Tuple[Tensor, Tensor]:
        """``(..., 2, time) -> (..., frames)`` ITD in seconds and ratio."""
        tau, ratio, _ = self.model.offline(audio.to(self.dtype))
        return tau[0], ratio[0]

    def estimate(self, audio: Tensor) -> Track:
        """The per-frame track of a ``(2, time)`` recording."""
        if audio.dim() != 2:
            raise ValueError(f"expected audio shaped (2, time), got {list(audio.shape)}")
        taus, ratios, confidences = self.model.offline(audio.to(self.dtype))
        tau, ratio = taus[0], ratios[0]
        p = self.params
        az = azimuth_from_itd(tau, p.ear_distance_m, p.c, p.head)
        good = select_frames(ratio, p.low, p.high)
        times = frame_times(tau.size(-1), self.frame_length, self.hop, self.sample_rate)
        return Track(times, tau, az, ratio, good, confidences[0],
                     speech=self.model.offline_speech(audio.to(self.dtype)))

    def evaluate(self, recordings: Sequence[Recording], lam: float = 0.5,
                 progress: bool = False) -> Evaluation:
        """Metrics of METHOD.md per recording and the four weighted objectives; with
        ``progress``, a bar over the recordings on standard error."""
        from tqdm.auto import tqdm

        if not recordings:
            raise ValueError("no recordings to evaluate (is the split empty?)")
        results, tracks = [], []
        for rec in tqdm(recordings, desc="evaluate", unit="recording", disable=not progress):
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
    return geometry_of(params, sample_rate).history_length


def frame_errors(track: Track, rec: Recording) -> Tuple[Tensor, Tensor, Tensor]:
    """Each frame's speech flag, azimuth error (rad, estimate minus truth) and front-back
    confusion against the recording's labels, each ``(frames,)``."""
    speech, truth = rec.labels.frames(track.times)
    error, confused = angular_error(track.azimuth.to(torch.float64), truth)
    return speech, error, confused


def recording_turn_errors(track: Track, rec: Recording) -> Tuple[Tensor, Tensor]:
    """The absolute errors (deg) of the good speech frames, the frames the MAE is taken
    over, and their talker turns, each ``(kept,)``
    (:func:`~torchdoa.functional.metrics.kept_turn_errors`)."""
    speech, error, _ = frame_errors(track, rec)
    return kept_turn_errors(error, track.good & speech, track.times, rec.labels.start_s,
                            rec.labels.end_s)


def score_track(track: Track, rec: Recording) -> RecordingResult:
    """Per-recording metrics of a track against the recording's labels."""
    speech, error, confused = frame_errors(track, rec)
    counts = frame_counts(track.good, speech, error, confused)
    s = scores(counts["n_good"], counts["n_speech"], counts["tp"], counts["sse"])
    tp = int(counts["tp"])
    mae = math.degrees(float(counts["sae"]) / tp) if tp else math.inf
    return RecordingResult(rec.id, rec.weight, float(s["precision"]), float(s["recall"]),
                           float(s["f1"]), float(s["mse"]), mae, len(track),
                           int(counts["n_speech"]), int(counts["n_good"]), bool(s["failed"]),
                           tp, float(counts["sse"]), int(counts["n_confused"]))


def objectives_of(results: Sequence[RecordingResult], frame_s: float,
                  lam: float = 0.5) -> Dict[str, float]:
    """The four weighted objectives of per-recording results."""
    def col(name, dtype=torch.float64):
        return torch.tensor([getattr(r, name) for r in results], dtype=dtype)

    obj = objectives_from_counts(col("n_good"), col("n_speech"), col("tp"), col("sse"),
                                 col("weight"), frame_s, lam)
    return {k: float(obj[k]) for k in OBJECTIVES}


__all__ = ["Pipeline", "Track", "history_length", "Evaluation", "RecordingResult", "score_track",
           "frame_errors", "recording_turn_errors",
           "objectives_of", "load_track_csv", "json_number"]
