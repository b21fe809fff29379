"""Binaural rendering of sources that move, heard by a head that turns.

A source is a dry signal and its position in the room over time; the head stands at a
fixed place and turns about its vertical axis (yaw). The dry signal is cut into blocks
of ``2 hop`` samples under a periodic Hann window (which sums to one at that hop); each
block is convolved with the binaural room response of the geometry at its centre and
the blocks are overlapped and added, so the response cross-fades from block to block.
The hop is 50 ms or the time the source's direction relative to the head takes to move
by 2 degrees, whichever is shorter; blocks with the same geometry share one response.
The early part of each response is exact at its geometry: image sources
(pyroomacoustics), HRTFs interpolated over direction with their onsets
(:class:`~torchdoa.simulation.hrir.HrtfTable`), fractional delays as phase; the direct
path's HRTF is interpolated bilinearly, each reflection's is its nearest measured one.
The diffuse tail is one long convolution, the same for every block.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch
from torch import Tensor
from torchaudio.functional import fftconvolve

from .hrir import SPEED_OF_SOUND, HrirSet, HrtfTable, directions, unit_vectors, wrap_deg
from .room import RoomSpec, diffuse_tail, image_sources

MAX_HOP_S = 0.05
MAX_STEP_DEG = 2.0


@dataclass
class Geometry:
    """Where a source is over time: ``position(t) (n,) -> (n, 3)`` in the room (m), and
    the head: its centre ``head_m`` and ``yaw(t) (n,) -> (n,)`` in degrees."""

    position: Callable[[np.ndarray], np.ndarray]
    head_m: np.ndarray
    yaw: Callable[[np.ndarray], np.ndarray]

    def relative(self, t: np.ndarray):
        """Direction of the source relative to the head at times ``(n,)``: azimuth and
        elevation in degrees and distance in m, each ``(n,)``."""
        az, el, d = directions(self.position(t) - self.head_m[None])
        return wrap_deg(az - self.yaw(t)), el, d


def block_hop(geometry: Geometry, duration_s: float, sample_rate: int) -> int:
    """Hop in samples: 50 ms, or less so that the relative direction (as a unit vector)
    moves by at most 2 degrees between block centres."""
    t = np.arange(0.0, duration_s + 0.01, 0.01)
    u = unit_vectors(*geometry.relative(t)[:2])
    step = np.degrees(np.arccos(np.clip((u[1:] * u[:-1]).sum(1), -1, 1)))
    rate = step.max(initial=0.0) / 0.01  # deg/s
    hop_s = MAX_HOP_S if rate <= 0 else min(MAX_HOP_S, MAX_STEP_DEG / rate)
    return max(int(hop_s * sample_rate), 16)


class Renderer:
    """Renders sources in one room (``None`` for free field) for one head at one place.

    ``render(dry, geometry)`` returns ``(2, time)``: the early part block by block, plus
    the diffuse tail when there is a room."""

    def __init__(self, hrirs: HrirSet, room: Optional[RoomSpec], sample_rate: int,
                 rng: np.random.Generator):
        if hrirs.sample_rate != sample_rate:
            raise ValueError(f"HRIRs at {hrirs.sample_rate} Hz for a {sample_rate} Hz scene")
        self.hrirs = hrirs
        self.room = room
        self.fs = sample_rate
        self.rng = rng
        self._tables = {}
        self._tail: Optional[Tensor] = None

    def table(self, nfft: int) -> HrtfTable:
        if nfft not in self._tables:
            self._tables[nfft] = HrtfTable(self.hrirs, nfft)
        return self._tables[nfft]

    def _images(self, geometry: Geometry, pos: np.ndarray, direct_only: bool):
        if self.room is None or direct_only:
            az, el, d = (x[:, None] for x in directions(pos - geometry.head_m[None]))
            mix = None if self.room is None else np.full(len(pos), np.inf)
            return d, 1.0 / (4 * math.pi * d), np.zeros_like(d, dtype=np.int64), az, el, mix
        im = image_sources(self.room, geometry.head_m, pos)
        mix = im.mixing_time_s()
        return im.distance_m, im.gain, im.order, im.azimuth_deg, im.elevation_deg, mix

    def responses(self, geometry: Geometry, times: np.ndarray, direct_only: bool = False):
        """Early binaural responses at ``times`` ``(n,)``: ``(n, 2, length)`` float32, and
        the mean direct-path delay (s). ``direct_only``: the direct path alone."""
        pos = geometry.position(times)
        yaw = geometry.yaw(times)
        key = np.round(np.concatenate([pos, yaw[:, None] / 100], 1), 4)
        uniq, inverse = np.unique(key, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        first = np.zeros(len(uniq), dtype=np.int64)
        first[inverse[::-1]] = np.arange(len(times))[::-1]
        d, g, order, az, el, mix = self._images(geometry, pos[first], direct_only)
        keep = np.isfinite(d) & (g > 0)
        if mix is not None:
            keep &= d / SPEED_OF_SOUND <= mix[:, None] + 1e-9
        delay = np.where(keep, d, 0.0) / SPEED_OF_SOUND * self.fs
        length = int(math.ceil(delay.max() + self.hrirs.taps + 4))  # fits every shifted HRIR
        nfft = 1 << max(int(math.ceil(math.log2(length))), int(math.ceil(math.log2(2 * self.hrirs.taps))))
        table = self.table(nfft)
        rel = wrap_deg(az - yaw[first][:, None])
        direct = (order == 0) & keep
        # the direct path: bilinear over direction, exact fractional delay as a phase
        p, i = np.nonzero(direct)
        spec = np.zeros((len(uniq), 2, nfft // 2 + 1), dtype=np.complex64)
        spec[p] = table.spectra(rel[p, i], el[p, i], delay[p, i]) * g[p, i, None, None].astype(np.float32)
        ir = torch.from_numpy(np.fft.irfft(spec, nfft, axis=-1)[..., :length].astype(np.float32))
        # reflections: the nearest measured HRIR at a fractional delay (linear between
        # the two samples around it), added in the time domain
        p, i = np.nonzero(~direct & keep)
        if len(p):
            near = self.hrirs.nearest_indices(rel[p, i], el[p, i])
            k = np.floor(delay[p, i]).astype(np.int64)
            frac = torch.from_numpy((delay[p, i] - k).astype(np.float32))[:, None, None]
            h = torch.from_numpy(self.hrirs.ir[near].astype(np.float32)) \
                * torch.from_numpy(g[p, i].astype(np.float32))[:, None, None]
            taps = self.hrirs.taps
            flat = ir.view(-1)  # (positions, 2, length) flattened
            base = (torch.from_numpy(p)[:, None, None] * 2 + torch.arange(2)[None, :, None]) * length \
                + torch.from_numpy(k)[:, None, None] + torch.arange(taps)[None, None]
            flat.index_add_(0, base.reshape(-1), (h * (1 - frac)).reshape(-1))
            flat.index_add_(0, (base + 1).reshape(-1), (h * frac).reshape(-1))
        ir = ir.numpy()
        direct_s = float(np.mean(d[direct & keep])) / SPEED_OF_SOUND
        return ir[inverse], direct_s

    def render(self, dry: np.ndarray, geometry: Geometry, start_s: float = 0.0,
               tail: bool = True, direct_only: bool = False) -> np.ndarray:
        """The source heard at the ears, ``(2, len(dry))``; ``dry[0]`` is emitted at
        ``start_s`` of the scene's clock. ``direct_only``: no reflections, only the
        direct path and the diffuse tail (a source on the robot's own body, close to
        the ears)."""
        n = len(dry)
        shifted = Geometry(lambda t: geometry.position(t + start_s), geometry.head_m,
                           lambda t: geometry.yaw(t + start_s))
        hop = block_hop(shifted, n / self.fs, self.fs)
        nb = int(math.ceil(n / hop)) + 1
        centres = np.arange(nb) * hop
        brir, direct_s = self.responses(shifted, centres / self.fs, direct_only)
        win = torch.hann_window(2 * hop, periodic=True, dtype=torch.float32)
        # block b covers samples (b - 1) hop .. (b + 1) hop, its window peaking at b hop
        x = torch.zeros((nb + 1) * hop, dtype=torch.float32)
        x[hop: hop + n] = torch.from_numpy(np.asarray(dry, dtype=np.float32))
        seg = x.unfold(0, 2 * hop, hop)[:nb] * win
        length = brir.shape[-1]
        nfft = 1 << int(math.ceil(math.log2(2 * hop + length - 1)))
        Y = torch.fft.rfft(seg, nfft)[:, None] * torch.fft.rfft(torch.from_numpy(brir), nfft)
        y = torch.fft.irfft(Y, nfft)  # (nb, 2, nfft)
        total = (nb - 1) * hop + nfft
        out = torch.zeros(2, total, dtype=torch.float32)
        idx = (torch.arange(nb)[:, None] * hop + torch.arange(nfft)[None]).reshape(-1)
        out.index_add_(1, idx, y.permute(1, 0, 2).reshape(2, -1))
        early = out[:, hop: hop + n]
        if tail and self.room is not None:
            times = centres / self.fs
            mix = direct_s + 0.005 if direct_only else float(np.median(self._mixing(shifted, times)))
            late_t = self.tail(mix, direct_s)
            src = torch.from_numpy(np.asarray(dry, dtype=np.float32))
            early = early + fftconvolve(src[None].expand(2, -1), late_t)[:, :n]
        return early.numpy()

    def tail(self, start_s: float, direct_s: float) -> Tensor:
        """The room's diffuse tail for a source whose direct sound arrives at
        ``direct_s``, from ``start_s`` on, ``(2, length)``: one realisation per renderer
        (1024 directions cost about a second), drawn from time 0 and shifted to
        ``start_s``, scaled by the share of the late energy the decay leaves after it
        (at the 500 Hz-1 kHz RT60, the band the ITD is read in)."""
        if self._tail is None:
            self._tail = torch.from_numpy(diffuse_tail(self.room, 0.0, 0.0, self.hrirs, self.rng)
                                          .astype(np.float32))
        decay = 6 * math.log(10) / self.room.rt60_s
        gain = math.exp(-decay * max(start_s, 0.0) / 2) * math.exp(decay * min(direct_s, start_s) / 2)
        shift = int(round(start_s * self.fs))
        return torch.nn.functional.pad(self._tail, (shift, 0)) * gain

    def _mixing(self, geometry: Geometry, times: np.ndarray) -> np.ndarray:
        sel = times[:: max(len(times) // 16, 1)]
        return image_sources(self.room, geometry.head_m, geometry.position(sel)).mixing_time_s()

