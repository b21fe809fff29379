"""Rooms: the early reflections by pyroomacoustics' image sources, the late part as a
diffuse tail with the requested decay.

A binaural room response is the sum, over the image sources up to ``early_order``
that arrive before the mixing time, of the HRIR of the image's direction relative to
the head, delayed by its path and scaled by its wall reflections and ``1 / (4 pi d)``;
after the mixing time it is a diffuse tail: independent decaying noises arriving from
directions all over the sphere through the head's HRIRs, each frequency decaying with
its own RT60, the level the late energy of Sabine's theory. The tail does not depend on
where the talker is, so a moving talker changes only the early part.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .hrir import SPEED_OF_SOUND, HrirSet, directions

#: Reverberation time per octave band relative to ``rt60_s`` (the 500 Hz - 1 kHz value):
#: longer in the bass, shorter in the treble where furnishings and air absorb more, a
#: typical furnished room's shape.
RT60_BAND_RATIO = {125.0: 1.15, 250.0: 1.1, 500.0: 1.0, 1000.0: 1.0, 2000.0: 0.9, 4000.0: 0.75,
                   8000.0: 0.6}


@dataclass(frozen=True)
class RoomSpec:
    """A shoebox room: ``size_m`` (x, y, z), its reverberation time at 500 Hz - 1 kHz,
    its shape over frequency (``band_ratio``: octave centre in Hz to the ratio of that
    band's RT60 to ``rt60_s``, log-linear between centres), and the order of the image
    sources rendered with HRIRs."""

    size_m: tuple
    rt60_s: float
    early_order: int = 3
    band_ratio: tuple = tuple(RT60_BAND_RATIO.items())

    @property
    def volume_m3(self) -> float:
        x, y, z = self.size_m
        return x * y * z

    @property
    def surface_m2(self) -> float:
        x, y, z = self.size_m
        return 2 * (x * y + x * z + y * z)

    @property
    def absorption(self) -> float:
        """Wall energy absorption for ``rt60_s`` by Sabine's formula (pyroomacoustics);
        the image sources reflect with it at every frequency."""
        import pyroomacoustics as pra

        return float(pra.inverse_sabine(self.rt60_s, list(self.size_m), c=SPEED_OF_SOUND)[0])

    def rt60_at(self, freqs_hz: np.ndarray) -> np.ndarray:
        """RT60 (s) at ``freqs_hz``, from ``band_ratio``."""
        centres, ratio = np.array(self.band_ratio).T
        logf = np.log(np.clip(freqs_hz, centres[0], centres[-1]))
        return self.rt60_s * np.interp(logf, np.log(centres), ratio)

    def late_energy(self, freqs_hz=None):
        """Energy of the reverberant field, ``sum h^2`` over the whole response, for a
        source whose direct sound at distance d has amplitude ``1 / (4 pi d)``: the
        steady-state ratio of Sabine's theory, ``1 / (pi R)``, ``R = S a / (1 - a)``,
        with ``a`` from the RT60 (at ``freqs_hz`` when given)."""
        rt60 = self.rt60_s if freqs_hz is None else self.rt60_at(np.asarray(freqs_hz))
        a = np.clip(0.161 * self.volume_m3 / (self.surface_m2 * rt60), 1e-4, 0.99)
        return (1 - a) / (math.pi * self.surface_m2 * a)


@dataclass
class Images:
    """The image sources of each source position, relative to the head: arrays
    ``(positions, images)`` of distance (m), gain (reflections and ``1 / (4 pi d)``),
    order, and world azimuth and elevation of the arrival direction (deg)."""

    distance_m: np.ndarray
    gain: np.ndarray
    order: np.ndarray
    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray

    def mixing_time_s(self) -> np.ndarray:
        """Per position, when the first image of the highest order arrives: after it the
        image set is incomplete and the diffuse tail takes over ``(positions,)``."""
        top = self.order.max()
        d = np.where(self.order == top, self.distance_m, np.inf)
        return d.min(1) / SPEED_OF_SOUND


def image_sources(room: RoomSpec, head_m: Sequence[float], sources_m: np.ndarray) -> Images:
    """Image sources up to ``room.early_order`` of each source position ``(n, 3)``, by
    pyroomacoustics' shoebox image-source model."""
    import pyroomacoustics as pra

    sources_m = np.atleast_2d(np.asarray(sources_m, dtype=np.float64))
    size = np.asarray(room.size_m, dtype=np.float64)
    for p in [np.asarray(head_m, dtype=np.float64)[None], sources_m]:
        out = np.any((p <= 0) | (p >= size), axis=1)
        if out.any():
            raise ValueError(f"position {p[out][0].round(3).tolist()} (and {out.sum() - 1} more) is "
                             f"outside the room {size.round(3).tolist()}")
    pr = pra.ShoeBox(size, fs=16000, materials=pra.Material(room.absorption),
                     max_order=room.early_order, air_absorption=False)
    for s in sources_m:
        pr.add_source(s)
    pr.add_microphone(np.asarray(head_m, dtype=np.float64))
    pr.image_source_model()
    n_img = max(s.images.shape[1] for s in pr.sources)
    shape = (len(sources_m), n_img)
    dist, gain, order = np.full(shape, np.inf), np.zeros(shape), np.full(shape, -1)
    az, el = np.zeros(shape), np.zeros(shape)
    for k, s in enumerate(pr.sources):
        a, e, d = directions(s.images.T - np.asarray(head_m)[None])
        m = len(d)
        dist[k, :m] = d
        gain[k, :m] = s.damping[0] / (4 * math.pi * d)
        order[k, :m] = s.orders
        az[k, :m] = a
        el[k, :m] = e
    return Images(dist, gain, order, az, el)


def random_directions(count: int, rng: np.random.Generator):
    """``count`` directions drawn uniformly over the sphere: azimuth and elevation in
    degrees, each ``(count,)``."""
    z = rng.uniform(-1.0, 1.0, count)
    return rng.uniform(-180.0, 180.0, count), np.degrees(np.arcsin(z))


def diffuse_field(signals: np.ndarray, hrirs: HrirSet, rng: np.random.Generator) -> np.ndarray:
    """A diffuse field at the ears, ``(2, time)``: the independent ``signals``
    ``(count, time)`` arriving as plane waves from ``count`` directions drawn uniformly
    over the sphere (each through the nearest measured HRIR), summed and divided by
    ``sqrt(count)``. The head's shadow and the interaural delays of every direction are
    in it, so its interaural coherence is the head's own, not a free-field model's."""
    import torch

    count, n = signals.shape
    az, el = random_directions(count, rng)
    near = hrirs.nearest_indices(az, el)
    nfft = 1 << int(math.ceil(math.log2(n + hrirs.taps - 1)))
    S = torch.fft.rfft(torch.from_numpy(np.asarray(signals, dtype=np.float32)), nfft)
    H = torch.fft.rfft(torch.from_numpy(hrirs.ir[near].astype(np.float32)), nfft)
    y = torch.fft.irfft(torch.einsum("jf,jef->ef", S, H), nfft)[:, :n]
    return y.numpy() / math.sqrt(count)


def diffuse_noise(n: int, hrirs: HrirSet, rng: np.random.Generator, spectrum=None) -> np.ndarray:
    """Stationary diffuse noise at the ears, ``(2, n)`` of unit power: per frequency, two
    channels with the cross-spectral matrix of incoherent plane waves from every measured
    direction of the head (``mean_j H_j H_j^H`` over the HRIRs, on a 512-point grid
    interpolated to the ``n``-point one), drawn as its Cholesky factor times complex white
    noise; ``spectrum (n // 2 + 1,)`` shapes the power. Every direction at once, so no few
    directions stand out as a :func:`diffuse_field` of a few plane waves would."""
    coarse = np.fft.rfft(hrirs.ir, 512, axis=-1)  # (J, 2, 257)
    c = np.einsum("jaf,jbf->fab", coarse, coarse.conj()) / len(coarse)
    fc = np.fft.rfftfreq(512, 1.0 / hrirs.sample_rate)
    fn = np.fft.rfftfreq(n, 1.0 / hrirs.sample_rate)
    cn = np.empty((len(fn), 2, 2), dtype=np.complex128)
    for a in range(2):
        for b in range(2):
            cn[:, a, b] = np.interp(fn, fc, c[:, a, b].real) + 1j * np.interp(fn, fc, c[:, a, b].imag)
    load = 1e-9 * np.trace(cn, axis1=1, axis2=2).real.max()
    chol = np.linalg.cholesky(cn + load * np.eye(2)[None])
    w = (rng.standard_normal((len(fn), 2)) + 1j * rng.standard_normal((len(fn), 2))) / math.sqrt(2)
    spec = np.einsum("fab,fb->af", chol, w)
    if spectrum is not None:
        spec = spec * np.sqrt(spectrum)[None]
    x = np.fft.irfft(spec, n, axis=-1)
    return (x / np.sqrt(np.mean(x * x))).astype(np.float32)


def decaying_noise(room: RoomSpec, count: int, start_s: float, direct_s: float, sample_rate: int,
                   rng: np.random.Generator) -> np.ndarray:
    """``count`` independent noises ``(count, length)`` (index 0 at time 0) that start at
    ``start_s``: Gaussian in the short-time Fourier domain (torch's STFT, 512 points, hop
    128), each bin decaying at its own RT60 (:meth:`RoomSpec.rt60_at`; 60 dB of energy
    in RT60), each holding the share of :meth:`RoomSpec.late_energy` (per bin) that
    Sabine's exponential decay from the direct sound at ``direct_s`` leaves after
    ``start_s``, faded in over 5 ms."""
    import torch

    n_fft, hop = 512, 128
    f = np.fft.rfftfreq(n_fft, 1.0 / sample_rate)
    rt60 = room.rt60_at(f)
    length = int(math.ceil((start_s + 1.2 * rt60.max()) * sample_rate))
    frames = length // hop + 1
    decay = 6 * math.log(10) / rt60  # energy decay rate per bin, 1/s
    t = np.arange(frames) * hop / sample_rate
    energy_after = room.late_energy(f) * np.exp(-decay * max(start_s - direct_s, 0.0))
    # power density per bin: E decay exp(-decay (t - start)) per second
    env = np.sqrt(energy_after * decay / sample_rate)[:, None] \
        * np.exp(-decay[:, None] * np.maximum(t - start_s, 0.0)[None] / 2) * (t >= start_s - 0.01)[None]
    w = rng.standard_normal((count, 2, len(f), frames))
    spec = (w[:, 0] + 1j * w[:, 1]) * env[None] / math.sqrt(2)
    win = torch.hann_window(n_fft, dtype=torch.float64)
    x = torch.istft(torch.from_numpy(spec), n_fft, hop, window=win, length=length).numpy()
    # istft leaves a per-sample variance of mean(|S|^2) / (1.5 n_fft) for independent
    # bins (1 / n_fft from the inverse FFT, 1.5 the sum of the squared Hann windows at
    # hop n_fft / 4, divided out once)
    x *= math.sqrt(1.5 * n_fft)
    fade = np.clip((np.arange(length) / sample_rate - start_s) / 0.005, 0.0, 1.0)
    return x * fade


def diffuse_tail(room: RoomSpec, start_s: float, direct_s: float, hrirs: HrirSet,
                 rng: np.random.Generator, directions: int = 1024) -> np.ndarray:
    """The late binaural response from ``start_s`` on, ``(2, length)`` (index 0 at time
    0): :func:`decaying_noise` from ``directions`` directions as a :func:`diffuse_field`.
    Each direction's noise reaches both ears, so it correlates them at that direction's
    interaural delay; with too few directions (128) a frozen tail has a few that stand
    out and pull GCC towards a consistent wrong delay, hence 1024."""
    noise = decaying_noise(room, directions, start_s, direct_s, hrirs.sample_rate, rng)
    return diffuse_field(noise, hrirs, rng)
