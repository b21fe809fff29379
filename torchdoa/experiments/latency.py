"""Onset-to-DOA latency as in the paper's Fig. 18, measured by streaming recordings.

A recording is streamed in fixed chunks (10 ms) through the streaming module. A frame's
DOA is available when the chunk holding its last sample has been processed, so its
availability time is that chunk's end plus the chunk's measured compute time. For each
labelled speech onset the latency is the time from the onset to the first good DOA
within ``tolerance_deg`` of the truth that becomes available after the onset and before
the talker's turn is over (its row's end plus one frame, or the next onset).

The thresholds are the configuration's, or, with ``held_out=True``, those that the
project's threshold fit (:func:`torchdoa.compare.held_out_thresholds`) picks at each
frame size on the other recordings: each recording is then streamed with thresholds
that never saw its labels.
"""
import time
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import numpy as np
import torch

from ..core.streaming import StreamingDOA, script
from ..functional.metrics import frontal_azimuth
from ..functional.voice import OPEN_HIGH
from ..io.columns import AZIMUTH, GOOD, ROW_COLUMNS, TIME
from ..io.config import Params
from ..io.dataset import Labels, Recording
from ..tuning.thresholds import held_out_thresholds

CHUNK_S = 0.01


@dataclass
class StreamRun:
    """Rows of a streamed recording (``(frames, 6)``), when each became available
    (seconds of stream time) and the compute time of every chunk (seconds)."""

    rows: np.ndarray
    available_s: np.ndarray
    chunk_compute_s: np.ndarray


def stream_recording(module, audio: torch.Tensor, sample_rate: int,
                     chunk_s: float = CHUNK_S) -> StreamRun:
    """Stream ``(2, time)`` audio through ``module`` (eager or TorchScript) in chunks."""
    module.reset()
    n = max(1, int(round(chunk_s * sample_rate)))
    audio = audio.to(torch.float32)
    rows: List[np.ndarray] = []
    available: List[np.ndarray] = []
    compute = []
    for i in range(0, audio.size(1), n):
        chunk = audio[:, i:i + n].contiguous()
        t0 = time.perf_counter()
        out = module(chunk)
        dt = time.perf_counter() - t0
        compute.append(dt)
        if out.size(0):
            rows.append(out.double().numpy())
            end_s = (i + chunk.size(1)) / sample_rate
            available.append(np.full(out.size(0), end_s + dt))
    # stream_stages >= 2: the last frames' rows, available once the stream has ended
    out = module.flush()
    if out.size(0):
        rows.append(out.double().numpy())
        available.append(np.full(out.size(0), audio.size(1) / sample_rate))
    return StreamRun(np.concatenate(rows) if rows else np.zeros((0, len(ROW_COLUMNS))),
                     np.concatenate(available) if available else np.zeros(0),
                     np.asarray(compute))


def onset_latencies(run: StreamRun, labels: Labels, frame_s: float,
                    tolerance_deg: float = 20.0) -> np.ndarray:
    """Latency in seconds of every labelled onset, ``nan`` where no good DOA within
    the tolerance came during the turn. ``(rows,)``."""
    start = labels.start_s.numpy()
    end = labels.end_s.numpy()
    az0 = labels.azimuth_start_deg.numpy()
    az1 = labels.azimuth_end_deg.numpy()
    t, az, good = run.rows[:, TIME], np.degrees(run.rows[:, AZIMUTH]), run.rows[:, GOOD] > 0
    out = np.full(len(start), np.nan)
    for i in range(len(start)):
        stop = end[i] + frame_s
        if i + 1 < len(start):
            stop = min(stop, start[i + 1])
        # Truth at the frame's centre, held at the row's ends outside it.
        frac = np.clip((t - start[i]) / max(end[i] - start[i], 1e-12), 0.0, 1.0)
        truth = az0[i] + frac * (az1[i] - az0[i])
        truth = np.degrees(frontal_azimuth(torch.from_numpy(np.radians(truth))).numpy())
        hit = (good & (run.available_s >= start[i]) & (run.available_s < stop)
               & (np.abs(az - truth) <= tolerance_deg))
        if hit.any():
            out[i] = run.available_s[hit].min() - start[i]
    return out


@dataclass
class LatencyRow:
    frame_s: float
    n_onsets: int
    n_detected: int
    mean_s: float
    std_s: float
    median_s: float
    compute_median_ms: float
    compute_p99_ms: float
    # Per recording (low, high) when they were fitted on the other recordings.
    thresholds: Tuple[Tuple[float, float], ...] = ()

    def thresholds_text(self, ids: Sequence[str]) -> str:
        """The fitted thresholds, one ``id low < r < high`` per recording."""
        return ", ".join(f"{i} {lo:.3g} < r < {'inf' if hi >= OPEN_HIGH else f'{hi:.3g}'}"
                         for i, (lo, hi) in zip(ids, self.thresholds, strict=True))

    def markdown(self) -> str:
        return (f"| {self.frame_s:.2f} | {self.n_onsets} | {self.n_detected} | "
                f"{self.mean_s:.3f} | {self.std_s:.3f} | {self.median_s:.3f} | "
                f"{self.compute_median_ms:.3f} | "
                f"{self.compute_p99_ms:.3f} |")


LATENCY_HEADER = ("| frame (s) | onsets | detected | latency mean (s) | latency std (s) | "
                  "latency median (s) | compute median (ms/chunk) | compute p99 (ms/chunk) |\n"
                  "|---|---|---|---|---|---|---|---|")


def summarize(frame_s: float, latencies: np.ndarray, compute_s: np.ndarray) -> LatencyRow:
    found = latencies[~np.isnan(latencies)]
    nan = float("nan")
    return LatencyRow(frame_s, int(latencies.size), int(found.size),
                      float(found.mean()) if found.size else nan,
                      float(found.std()) if found.size else nan,
                      float(np.median(found)) if found.size else nan,
                      float(np.median(compute_s) * 1e3), float(np.percentile(compute_s, 99) * 1e3))


def latency_table(recordings: Sequence[Recording], params: Params, frames: Sequence[float],
                  chunk_s: float = CHUNK_S, tolerance_deg: float = 20.0,
                  progress=None, held_out: bool = False, objective: str = "joint",
                  lam: float = 0.5) -> List[LatencyRow]:
    """One :class:`LatencyRow` per frame size, streaming every recording through the
    TorchScript module of ``params`` with that frame size (and, with ``held_out``, the
    thresholds fitted by ``objective`` on the other recordings)."""
    fs = recordings[0].sample_rate
    rows = []
    for frame_s in frames:
        p = params.replace(frame_s=frame_s)
        fits = held_out_thresholds(recordings, p, objective, lam) if held_out else []
        module = None if held_out else script(StreamingDOA(p, fs))
        lat, compute = [], []
        for i, rec in enumerate(recordings):
            if held_out:
                module = script(StreamingDOA(p.replace(low=fits[i][0], high=fits[i][1]), fs))
            run = stream_recording(module, rec.audio, rec.sample_rate, chunk_s)
            lat.append(onset_latencies(run, rec.labels, frame_s, tolerance_deg))
            compute.append(run.chunk_compute_s)
        row = summarize(frame_s, np.concatenate(lat), np.concatenate(compute))
        row.thresholds = tuple(fits)
        rows.append(row)
        if progress is not None:
            progress(f"frame {frame_s:.2f} s: done")
    return rows
