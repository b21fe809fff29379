"""Dry source signals: speech from a folder of recordings, noise from a folder (or the
label gaps of a labelled dataset), and synthetic robot sounds: servo motors in motion
bursts, a cooling fan, knocks and steps. Mono ``(time,)`` float32 arrays at the scene's
rate."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

AUDIO_SUFFIXES = (".wav", ".flac", ".ogg")


def _load_mono(path: Path, sample_rate: int) -> np.ndarray:
    import soundfile as sf
    import torch
    import torchaudio.functional as AF

    data, fs = sf.read(str(path), dtype="float32", always_2d=True)
    x = torch.from_numpy(np.ascontiguousarray(data.mean(1)))
    if fs != sample_rate:
        x = AF.resample(x, fs, sample_rate)
    return x.numpy()


def trim_silence(x: np.ndarray, sample_rate: int, threshold_db: float = -40.0) -> np.ndarray:
    """``x`` without its leading and trailing 10 ms blocks more than ``threshold_db``
    below the loudest block."""
    hop = max(sample_rate // 100, 1)
    n = len(x) // hop
    if n == 0:
        return x
    p = (x[: n * hop].reshape(n, hop) ** 2).mean(1)
    on = np.nonzero(p >= p.max() * 10 ** (threshold_db / 10))[0]
    return x[on[0] * hop: (on[-1] + 1) * hop]


@dataclass
class Corpus:
    """The audio files of a folder (searched recursively, in sorted order), loaded when
    first drawn, trimmed of silence, at ``sample_rate``."""

    files: List[Path]
    sample_rate: int
    name: str = ""
    _cache: Dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    @classmethod
    def from_dir(cls, folder: Union[str, Path], sample_rate: int) -> Corpus:
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"no folder {folder}")
        files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in AUDIO_SUFFIXES)
        if not files:
            raise ValueError(f"{folder}: no audio files ({', '.join(AUDIO_SUFFIXES)})")
        return cls(files, sample_rate, folder.name)

    def __len__(self) -> int:
        return len(self.files)

    def get(self, i: int) -> np.ndarray:
        if i not in self._cache:
            self._cache[i] = trim_silence(_load_mono(self.files[i], self.sample_rate), self.sample_rate)
        return self._cache[i]

    def draw(self, rng: np.random.Generator, min_s: float = 0.4,
             max_s: float = 6.0) -> Tuple[str, np.ndarray]:
        """A random file of ``min_s`` to ``max_s`` seconds (its name and samples)."""
        for _ in range(200):
            i = int(rng.integers(len(self.files)))
            x = self.get(i)
            if min_s * self.sample_rate <= len(x) <= max_s * self.sample_rate:
                return self.files[i].stem, x
        raise ValueError(f"corpus {self.name}: no file of {min_s} to {max_s} s in 200 draws")


def talkers(folder: Union[str, Path], sample_rate: int) -> List[Corpus]:
    """The talkers of a speech folder: one :class:`Corpus` per subfolder that holds audio
    files, or the folder itself as one talker when its subfolders hold none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"no speech folder {folder}")
    subs = [d for d in sorted(folder.iterdir()) if d.is_dir()
            and any(p.suffix.lower() in AUDIO_SUFFIXES for p in d.rglob("*"))]
    if subs:
        return [Corpus.from_dir(d, sample_rate) for d in subs]
    return [Corpus.from_dir(folder, sample_rate)]


def dataset_gaps(root: Union[str, Path], sample_rate: int, margin_s: float = 0.3,
                 min_s: float = 1.0) -> List[np.ndarray]:
    """The stretches outside every label row (less ``margin_s`` at each side) of a
    labelled dataset's recordings, mean of the two ears: its room, robot and foley
    noise without the talker."""
    from ..io.dataset import load_dataset

    ds = load_dataset(root, resample_to=sample_rate)
    out = []
    for rec in ds.recordings:
        x = rec.audio.mean(0).numpy()
        edges = [0.0] + [v for s, e in zip(rec.labels.start_s.tolist(), rec.labels.end_s.tolist(),
                                           strict=True) for v in (s, e)] + [rec.duration_s]
        for a, b in zip(edges[0::2], edges[1::2], strict=True):
            a, b = a + margin_s, b - margin_s
            if b - a >= min_s:
                out.append(x[int(a * sample_rate): int(b * sample_rate)].astype(np.float32))
    return out


def noise_clips(folder: Union[str, Path], sample_rate: int) -> List[np.ndarray]:
    """Noise material from ``folder``: the label gaps when it is a labelled dataset
    (``dataset.json``), else every audio file in it."""
    folder = Path(folder)
    if (folder / "dataset.json").is_file():
        clips = dataset_gaps(folder, sample_rate)
    else:
        corpus = Corpus.from_dir(folder, sample_rate)
        clips = [_load_mono(p, sample_rate) for p in corpus.files]
    clips = [c for c in clips if len(c) >= sample_rate // 2]
    if not clips:
        raise ValueError(f"{folder}: no noise clip of at least 0.5 s")
    return clips


def loop_excerpt(clip: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` samples of ``clip`` from a random start, looped with cross-fades of up to
    50 ms at 16 kHz."""
    fade = min(800, len(clip) // 4)
    clip = np.roll(clip.astype(np.float32), -int(rng.integers(len(clip))))
    ramp = np.linspace(0.0, 1.0, fade, dtype=np.float32)
    out = clip.copy()
    while len(out) < n:
        out[len(out) - fade:] = out[len(out) - fade:] * (1 - ramp) + clip[:fade] * ramp
        out = np.concatenate([out, clip[fade:]])
    return out[:n]


def motion_envelope(duration_s: float, sample_rate: int, rng: np.random.Generator,
                    mode: str, burst_s=(0.8, 3.0), gap_s=(1.0, 6.0),
                    ramp_s: float = 0.15) -> Tuple[np.ndarray, List[Tuple[float, float]]]:
    """Motor activity ``(time,)`` in [0, 1] and its knots ``(time_s, activity)``:
    ``"throughout"`` (always moving), ``"bursts"`` (bursts of ``burst_s`` seconds with
    gaps of ``gap_s`` between them) or ``"none"``; ramps of ``ramp_s`` at each edge."""
    n = int(round(duration_s * sample_rate))
    if mode == "none":
        return np.zeros(n, np.float32), [(0.0, 0.0), (duration_s, 0.0)]
    if mode == "throughout":
        return np.ones(n, np.float32), [(0.0, 1.0), (duration_s, 1.0)]
    if mode != "bursts":
        raise ValueError(f"unknown motion mode {mode!r}: none, bursts or throughout")
    knots = [(0.0, 0.0)]
    t = float(rng.uniform(*gap_s)) / 2
    # a burst needs its two ramps and the ramp before the end: a later start would put
    # its knots out of order
    while t + ramp_s * 3 < duration_s:
        length = float(rng.uniform(*burst_s))
        end = min(t + length, duration_s - ramp_s)
        knots += [(t, 0.0), (t + ramp_s, 1.0), (end - ramp_s, 1.0), (end, 0.0)]
        t = end + float(rng.uniform(*gap_s))
    knots.append((duration_s, 0.0))
    kt, kv = np.array(knots).T
    env = np.interp(np.arange(n) / sample_rate, kt, kv).astype(np.float32)
    return env, [(float(a), float(b)) for a, b in knots]


def servo_noise(envelope: np.ndarray, sample_rate: int, rng: np.random.Generator) -> np.ndarray:
    """A servo motor and its gearbox, running as ``envelope`` says: a whine at a
    fundamental that follows the motor speed (the envelope, with a slow random wander,
    from 60 to about 400 Hz) with harmonics falling as 1/k, and gear-mesh noise (band
    noise around 1.5-3 kHz, amplitude-modulated at 12 times the fundamental)."""
    n = len(envelope)
    t = np.arange(n) / sample_rate
    wander = np.interp(t, np.linspace(0, t[-1] if n else 1, 16), rng.uniform(0.7, 1.3, 16))
    f0 = (60 + rng.uniform(150, 300) * envelope) * wander
    phase = 2 * math.pi * np.cumsum(f0) / sample_rate
    whine = sum(np.sin(k * phase + rng.uniform(0, 2 * math.pi)) / k for k in range(1, 9)
                if np.all(k * f0 < sample_rate / 2))
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1.0 / sample_rate)
    centre = rng.uniform(1500, 3000)
    band = np.exp(-0.5 * ((f - centre) / (0.3 * centre)) ** 2)
    gear = np.fft.irfft(spec * band, n)
    gear *= (1 + 0.8 * np.sin(12 * phase)) / max(np.std(gear), 1e-12)
    x = (0.7 * whine + 0.5 * gear) * envelope
    return x.astype(np.float32)


def fan_noise(n: int, sample_rate: int, rng: np.random.Generator) -> np.ndarray:
    """A cooling fan: broadband noise falling 3 dB per octave above 200 Hz, and the
    blade-pass tone (90-180 Hz) with three harmonics."""
    f = np.fft.rfftfreq(n, 1.0 / sample_rate)
    shape = 1 / np.sqrt(np.maximum(f, 200.0) / 200.0)
    broad = np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) * shape, n)
    broad /= max(np.std(broad), 1e-12)
    t = np.arange(n) / sample_rate
    bpf = rng.uniform(90, 180)
    tone = sum(np.sin(2 * math.pi * k * bpf * t + rng.uniform(0, 2 * math.pi)) / k for k in range(1, 5))
    return (broad + 0.6 * tone).astype(np.float32)


def pink_spectrum(n: int, sample_rate: int) -> np.ndarray:
    """Power spectrum ``(n // 2 + 1,)`` falling as 1/f above 50 Hz (room and ventilation
    noise)."""
    return 1.0 / np.maximum(np.fft.rfftfreq(n, 1.0 / sample_rate), 50.0)


def impact_sound(sample_rate: int, rng: np.random.Generator) -> np.ndarray:
    """A knock, a step or a chair: a few damped modes (200 Hz - 4 kHz, 20-150 ms) struck
    by a short noise burst, 0.1-0.4 s long."""
    n = int(rng.uniform(0.1, 0.4) * sample_rate)
    t = np.arange(n) / sample_rate
    x = np.zeros(n)
    for _ in range(int(rng.integers(3, 8))):
        f = math.exp(rng.uniform(math.log(200), math.log(4000)))
        tau = rng.uniform(0.02, 0.15)
        x += rng.uniform(0.3, 1) * np.sin(2 * math.pi * f * t + rng.uniform(0, 6.3)) * np.exp(-t / tau)
    strike = int(0.004 * sample_rate)
    x[:strike] += rng.standard_normal(strike) * np.linspace(1, 0, strike)
    return (x / max(np.abs(x).max(), 1e-12)).astype(np.float32)


def power(x: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """Mean square of ``x`` ``(..., time)`` over the samples where ``mask`` ``(time,)``."""
    if mask is not None:
        x = x[..., mask]
    return float(np.mean(np.square(x, dtype=np.float64))) if x.size else 0.0

