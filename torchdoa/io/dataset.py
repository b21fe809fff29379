"""Reading and writing datasets in the ``torchdoa-dataset/1`` format.

A dataset is a folder with ``dataset.json``, two-channel WAV or FLAC files and one
label CSV per recording (``../shared/DATASET.md``). Loading checks everything and
either returns the whole dataset or raises :class:`DatasetError` naming the file
(and the CSV row); nothing is loaded half-way.
"""
import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np
import soundfile as sf
import torch
from torch import Tensor

from ..functional.metrics import label_frames

FORMAT = "torchdoa-dataset/1"
LABEL_HEADER = ["start_s", "end_s", "azimuth_start_deg", "azimuth_end_deg"]
YAW_HEADER = ["time_s", "yaw_deg"]
MOTION_HEADER = ["time_s", "activity"]
SPLITS = ("train", "test")


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message names the file."""


@dataclass
class Labels:
    """Annotated periods of direct speech: ``(rows,)`` float64 tensors."""

    start_s: Tensor
    end_s: Tensor
    azimuth_start_deg: Tensor
    azimuth_end_deg: Tensor

    def __len__(self) -> int:
        return int(self.start_s.numel())

    @classmethod
    def from_rows(cls, rows) -> "Labels":
        arr = torch.tensor(rows, dtype=torch.float64).reshape(-1, 4)
        return cls(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])

    def rows(self) -> List[List[float]]:
        return torch.stack([self.start_s, self.end_s, self.azimuth_start_deg,
                            self.azimuth_end_deg], 1).tolist()

    def frames(self, times: Tensor) -> Tuple[Tensor, Tensor]:
        """Which frames (centres ``times (frames,)`` in s) are speech, and their true
        azimuth relative to the head in rad (0 outside speech): bool and float64
        ``(frames,)``, as :func:`torchdoa.functional.metrics.label_frames`."""
        return label_frames(times, self.start_s, self.end_s, self.azimuth_start_deg,
                            self.azimuth_end_deg)


def _piecewise_linear(knot_t: Tensor, knot_v: Tensor, times: Tensor) -> Tensor:
    """Linear between knots, constant before the first and after the last: ``(n,)``."""
    t = times.to(torch.float64).contiguous()
    if knot_t.numel() == 1:
        return knot_v.expand(t.shape).clone()
    i = (torch.searchsorted(knot_t.contiguous(), t, right=True) - 1).clamp(0, knot_t.numel() - 2)
    frac = ((t - knot_t[i]) / (knot_t[i + 1] - knot_t[i])).clamp(0.0, 1.0)
    return knot_v[i] + frac * (knot_v[i + 1] - knot_v[i])


@dataclass
class YawTrack:
    """The head's yaw in the world frame (``REC.yaw.csv``): knots ``(knots,)`` float64,
    linear between knots and constant outside them; positive is turned left."""

    time_s: Tensor
    yaw_deg: Tensor

    def at(self, times: Tensor) -> Tensor:
        """Yaw in degrees at ``times`` ``(n,)``: ``(n,)`` float64."""
        return _piecewise_linear(self.time_s, self.yaw_deg, times)


@dataclass
class MotionTrack:
    """The robot's motor activity (``REC.motion.csv``, what its joint states would
    give): knots ``(knots,)`` float64, 0 still to 1 moving, linear between knots."""

    time_s: Tensor
    activity: Tensor

    def at(self, times: Tensor) -> Tensor:
        """Activity at ``times`` ``(n,)``: ``(n,)`` float64."""
        return _piecewise_linear(self.time_s, self.activity, times)


@dataclass
class Recording:
    """One labelled recording; ``audio`` is ``(2, time)``, channel 0 the left ear."""

    id: str
    audio: Tensor
    sample_rate: int
    labels: Labels
    split: str = "train"
    weight: float = 1.0
    notes: str = ""
    yaw: Optional[YawTrack] = None
    motion: Optional[MotionTrack] = None

    @property
    def duration_s(self) -> float:
        return self.audio.size(-1) / self.sample_rate


@dataclass
class Dataset:
    name: str
    sample_rate: int
    recordings: List[Recording]
    ear_distance_m: Optional[float] = None
    root: Optional[Path] = None
    extra: dict = field(default_factory=dict)

    def split(self, split: str = "all") -> List[Recording]:
        """The recordings of ``train``, ``test`` or ``all``."""
        if split == "all":
            return list(self.recordings)
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}: expected train, test or all")
        return [r for r in self.recordings if r.split == split]


def _csv_body(path: Path, header: List[str], what: str) -> List[Tuple[int, List[str]]]:
    """The non-empty rows of a CSV with its line numbers, after checking its header."""
    try:
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            found = next(reader, None)
            body = [(i, row) for i, row in enumerate(reader, start=2) if any(c.strip() for c in row)]
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read {what} file ({exc})") from exc
    if found is None or [h.strip() for h in found] != header:
        raise DatasetError(f"{path}: {what} header must be {','.join(header)}, "
                           f"got {','.join(found or [])!r}")
    return body


def read_labels(path: Union[str, Path]) -> Labels:
    """Read and check a label CSV (header, numbers, order, overlaps, azimuth range)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: label file not found")
    body = _csv_body(path, LABEL_HEADER, "label")
    rows = []
    prev_end = -math.inf
    for line, row in body:
        where = f"{path}, row {line}"
        if len(row) != 4:
            raise DatasetError(f"{where}: expected 4 values, got {len(row)}")
        try:
            start, end, a0, a1 = (float(v) for v in row)
        except ValueError as exc:
            raise DatasetError(f"{where}: not a number ({exc})") from exc
        if not all(math.isfinite(v) for v in (start, end, a0, a1)):
            raise DatasetError(f"{where}: values must be finite")
        if start < 0:
            raise DatasetError(f"{where}: start_s {start} is negative")
        if end <= start:
            raise DatasetError(f"{where}: end_s {end} <= start_s {start}")
        for a in (a0, a1):
            # [-180, 180): the full circle of the format's extension (+-90 frontal).
            if not -180.0 <= a < 180.0:
                raise DatasetError(f"{where}: azimuth {a} outside [-180, 180) degrees")
        if start < prev_end:
            if rows and start < rows[-1][0]:
                raise DatasetError(f"{where}: rows are not sorted by start_s")
            raise DatasetError(f"{where}: row overlaps the previous row (ends at {prev_end})")
        rows.append([start, end, a0, a1])
        prev_end = end
    return Labels.from_rows(rows)


def _read_knots(path: Union[str, Path], header: List[str], what: str) -> Tensor:
    """The knots ``(knots, 2)`` of a ``time_s,value`` CSV, checked (numbers, finite,
    strictly increasing times)."""
    path = Path(path)
    body = _csv_body(path, header, what)
    knots = []
    for line, row in body:
        try:
            t, v = (float(x) for x in row)
        except ValueError as exc:
            raise DatasetError(f"{path}, row {line}: expected two numbers ({exc})") from exc
        if not (math.isfinite(t) and math.isfinite(v)):
            raise DatasetError(f"{path}, row {line}: values must be finite")
        if knots and t <= knots[-1][0]:
            raise DatasetError(f"{path}, row {line}: time_s {t} not after the previous knot")
        knots.append((t, v))
    if not knots:
        raise DatasetError(f"{path}: no {what} knots")
    return torch.tensor(knots, dtype=torch.float64)


def read_yaw(path: Union[str, Path]) -> YawTrack:
    """Read and check a head-yaw CSV (``time_s,yaw_deg``, knots in time order)."""
    arr = _read_knots(path, YAW_HEADER, "yaw")
    return YawTrack(arr[:, 0], arr[:, 1])


def read_motion(path: Union[str, Path]) -> MotionTrack:
    """Read and check a motor-activity CSV (``time_s,activity``, activity in [0, 1])."""
    arr = _read_knots(path, MOTION_HEADER, "motion")
    if bool(((arr[:, 1] < 0) | (arr[:, 1] > 1)).any()):
        raise DatasetError(f"{path}: activity outside [0, 1]")
    return MotionTrack(arr[:, 0], arr[:, 1])


def _write_knots(header: List[str], t: Tensor, v: Tensor, path: Union[str, Path]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        for a, b in zip(t.tolist(), v.tolist(), strict=True):
            writer.writerow([f"{a:.6f}".rstrip("0").rstrip("."), f"{b:.6g}"])


def write_yaw(yaw: YawTrack, path: Union[str, Path]) -> None:
    _write_knots(YAW_HEADER, yaw.time_s, yaw.yaw_deg, path)


def write_motion(motion: MotionTrack, path: Union[str, Path]) -> None:
    _write_knots(MOTION_HEADER, motion.time_s, motion.activity, path)


def yaw_path(audio_path: Union[str, Path]) -> Path:
    """``REC.yaw.csv`` beside ``REC.flac`` (same stem)."""
    p = Path(audio_path)
    return p.with_name(p.stem + ".yaw.csv")


def motion_path(audio_path: Union[str, Path]) -> Path:
    """``REC.motion.csv`` beside ``REC.flac`` (same stem)."""
    p = Path(audio_path)
    return p.with_name(p.stem + ".motion.csv")


def write_labels(labels: Labels, path: Union[str, Path]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(LABEL_HEADER)
        for row in labels.rows():
            writer.writerow([f"{v:.6g}" for v in row])


def read_audio(path: Union[str, Path], expected_rate: Optional[int] = None,
               resample_to: Optional[int] = None) -> tuple:
    """Read a two-channel WAV or FLAC as a ``(2, time)`` float32 tensor.

    Args:
        expected_rate: raise when the file's rate differs (unless resampling).
        resample_to: resample to this rate with torchaudio.

    Returns:
        ``(audio, sample_rate)``.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: audio file not found")
    try:
        data, rate = sf.read(str(path), dtype="float32", always_2d=True)
    except Exception as exc:  # soundfile raises its own LibsndfileError and RuntimeError
        raise DatasetError(f"{path}: unreadable audio ({exc})") from exc
    if data.shape[1] != 2:
        raise DatasetError(f"{path}: expected 2 channels (left, right), got {data.shape[1]}")
    if not np.isfinite(data).all():
        raise DatasetError(f"{path}: audio holds NaN or infinite samples")
    audio = torch.from_numpy(np.ascontiguousarray(data.T))
    if resample_to is not None and rate != resample_to:
        import torchaudio.functional as AF

        audio = AF.resample(audio, rate, resample_to)
        rate = resample_to
    elif expected_rate is not None and rate != expected_rate:
        raise DatasetError(f"{path}: sample rate {rate} Hz differs from the manifest's "
                           f"{expected_rate} Hz (pass resample_to / --resample to convert)")
    return audio, int(rate)


def load_dataset(root: Union[str, Path], resample_to: Optional[int] = None) -> Dataset:
    """Load a whole dataset folder (or its ``dataset.json``) into memory."""
    root = Path(root)
    manifest = root / "dataset.json" if root.is_dir() else root
    root = manifest.parent
    if not manifest.is_file():
        raise DatasetError(f"{manifest}: dataset manifest not found")
    try:
        meta = json.loads(manifest.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{manifest}: not valid JSON ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{manifest}: unknown format {meta.get('format')!r}, expected {FORMAT!r}")
    rate = meta.get("sample_rate")
    if not isinstance(rate, int) or rate <= 0:
        raise DatasetError(f"{manifest}: sample_rate must be a positive integer, got {rate!r}")
    array = meta.get("array", {}) or {}
    ear = array.get("ear_distance_m")
    if ear is not None and not (isinstance(ear, (int, float)) and ear > 0):
        raise DatasetError(f"{manifest}: array.ear_distance_m must be positive, got {ear!r}")
    entries = meta.get("recordings")
    if not isinstance(entries, list) or not entries:
        raise DatasetError(f"{manifest}: 'recordings' must be a non-empty list")
    recordings = []
    seen = set()
    for i, entry in enumerate(entries):
        where = f"{manifest}, recordings[{i}]"
        for key in ("id", "audio", "labels"):
            if not isinstance(entry.get(key), str):
                raise DatasetError(f"{where}: missing {key!r}")
        if entry["id"] in seen:
            raise DatasetError(f"{where}: duplicate id {entry['id']!r}")
        seen.add(entry["id"])
        split = entry.get("split", "train")
        if split not in SPLITS:
            raise DatasetError(f"{where}: split must be train or test, got {split!r}")
        weight = entry.get("weight", 1)
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not weight > 0 \
                or not math.isfinite(weight):
            raise DatasetError(f"{where} ({entry['id']}): weight must be positive, got {weight!r}")
        audio, file_rate = read_audio(root / entry["audio"], rate, resample_to)
        labels = read_labels(root / entry["labels"])
        yaw_file = yaw_path(root / entry["audio"])
        yaw = read_yaw(yaw_file) if yaw_file.is_file() else None
        motion_file = motion_path(root / entry["audio"])
        motion = read_motion(motion_file) if motion_file.is_file() else None
        recordings.append(Recording(entry["id"], audio, file_rate, labels, split, float(weight),
                                    entry.get("notes", ""), yaw, motion))
    return Dataset(meta.get("name", root.name), resample_to or rate, recordings,
                   float(ear) if ear is not None else None, root)


def write_dataset(dataset: Dataset, root: Union[str, Path], audio_format: str = "flac") -> Path:
    """Write ``dataset`` as a ``torchdoa-dataset/1`` folder; returns the manifest path."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    array = {"type": "binaural", "channels": ["left", "right"]}
    if dataset.ear_distance_m is not None:
        array["ear_distance_m"] = dataset.ear_distance_m
    entries = []
    for rec in dataset.recordings:
        audio_name = f"{rec.id}.{audio_format}"
        sf.write(str(root / audio_name), rec.audio.T.numpy(), rec.sample_rate,
                 subtype="PCM_16" if audio_format in ("flac", "wav") else None)
        write_labels(rec.labels, root / f"{rec.id}.csv")
        if rec.yaw is not None:
            write_yaw(rec.yaw, yaw_path(root / audio_name))
        if rec.motion is not None:
            write_motion(rec.motion, motion_path(root / audio_name))
        entries.append({"id": rec.id, "audio": audio_name, "labels": f"{rec.id}.csv",
                        "split": rec.split, "weight": rec.weight, "notes": rec.notes})
    manifest = {"format": FORMAT, "name": dataset.name, "sample_rate": dataset.sample_rate,
                "array": array, "recordings": entries}
    path = root / "dataset.json"
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def example_path() -> Path:
    """The small example dataset shipped inside the package."""
    return Path(__file__).parents[1] / "data" / "example"
