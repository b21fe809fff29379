"""Head-related impulse responses: read from SOFA, made by a spherical-head model, varied
(ITD scaled to another ear distance, magnitude perturbed), and interpolated over direction.

Directions are in the head frame of ROS REP 103 and of the dataset format: azimuth 0
straight ahead, +90 to the left (channel 0's side), elevation +90 up. An
:class:`HrirSet` holds the responses as ``(directions, 2, taps)`` float64 arrays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Union

import numpy as np

SPEED_OF_SOUND = 343.0


@dataclass
class HrirSet:
    """Measured or modelled HRIRs: ``ir (directions, 2, taps)``, channel 0 the left ear;
    ``azimuth_deg`` and ``elevation_deg`` ``(directions,)``."""

    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    ir: np.ndarray
    sample_rate: int
    name: str
    ear_distance_m: float

    def __post_init__(self):
        if self.ir.ndim != 3 or self.ir.shape[1] != 2:
            raise ValueError(f"HRIRs must be (directions, 2, taps), got {self.ir.shape}")
        if not (self.azimuth_deg.shape == self.elevation_deg.shape == self.ir.shape[:1]):
            raise ValueError("one azimuth and one elevation per HRIR pair")
        self.azimuth_deg = wrap_deg(np.asarray(self.azimuth_deg, dtype=np.float64))

    @property
    def taps(self) -> int:
        return self.ir.shape[-1]

    def nearest(self, azimuth_deg: float, elevation_deg: float = 0.0) -> int:
        """Index of the measured direction nearest (great circle) to the one given."""
        return int(self.nearest_indices(np.array([azimuth_deg]), np.array([elevation_deg]))[0])

    def nearest_indices(self, azimuth_deg: np.ndarray, elevation_deg: np.ndarray) -> np.ndarray:
        """:meth:`nearest` of each of ``(m,)`` directions: ``(m,)`` indices."""
        grid = unit_vectors(self.azimuth_deg, self.elevation_deg)
        q = unit_vectors(np.asarray(azimuth_deg), np.asarray(elevation_deg))
        out = np.empty(len(q), dtype=np.int64)
        for s in range(0, len(q), 4096):  # bounded memory for many directions
            out[s: s + 4096] = np.argmax(q[s: s + 4096] @ grid.T, axis=1)
        return out


def wrap_deg(a):
    """Angles to ``[-180, 180)``."""
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0


def unit_vectors(azimuth_deg: np.ndarray, elevation_deg: np.ndarray) -> np.ndarray:
    """Directions as unit vectors ``(..., 3)`` (x forward, y left, z up)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)


def directions(v: np.ndarray):
    """Azimuth and elevation (deg) and length (m) of vectors ``(..., 3)`` (x forward, y
    left, z up), each ``(...)``: the inverse of :func:`unit_vectors`."""
    d = np.linalg.norm(v, axis=-1)
    az = np.degrees(np.arctan2(v[..., 1], v[..., 0]))
    el = np.degrees(np.arcsin(np.clip(v[..., 2] / d, -1, 1)))
    return az, el, d


def _resample(ir: np.ndarray, orig: int, new: int) -> np.ndarray:
    if orig == new:
        return ir
    import torch
    import torchaudio.functional as AF

    return AF.resample(torch.from_numpy(np.ascontiguousarray(ir)), orig, new).numpy()


def read_sofa(path: Union[str, Path], sample_rate: int = 16000) -> HrirSet:
    """Read an AES69 ``SimpleFreeFieldHRIR`` file with sofar, resampled to ``sample_rate``
    (torchaudio's windowed sinc). Receiver 0 must be the left ear (positive y)."""
    import sofar

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no SOFA file {path}")
    sofa = sofar.read_sofa(str(path), verify=False, verbose=False)
    conv = str(sofa.GLOBAL_SOFAConventions)
    if conv not in ("SimpleFreeFieldHRIR", "GeneralFIR"):
        raise ValueError(f"{path}: SOFA convention {conv} is not a set of impulse responses "
                         "(SimpleFreeFieldHRIR or GeneralFIR)")
    ir = np.asarray(sofa.Data_IR, dtype=np.float64)
    if ir.ndim != 3 or ir.shape[1] != 2:
        raise ValueError(f"{path}: expected 2 receivers, got Data.IR of shape {ir.shape}")
    pos = np.asarray(sofa.SourcePosition, dtype=np.float64)
    if "cartesian" in str(sofa.SourcePosition_Type).lower():
        az = np.degrees(np.arctan2(pos[:, 1], pos[:, 0]))
        el = np.degrees(np.arctan2(pos[:, 2], np.hypot(pos[:, 0], pos[:, 1])))
    else:
        az, el = pos[:, 0], pos[:, 1]
    rec = np.asarray(sofa.ReceiverPosition, dtype=np.float64).reshape(2, -1)
    if rec[0, 1] < rec[1, 1]:
        ir = ir[:, ::-1]
    ear = float(abs(rec[0, 1] - rec[1, 1])) or 0.18
    fs = int(round(float(np.asarray(sofa.Data_SamplingRate).ravel()[0])))
    return HrirSet(az, el, _resample(ir, fs, sample_rate), sample_rate, path.stem, ear)


def spherical_head(ear_distance_m: float = 0.18, ear_angle_deg: float = 100.0,
                   sample_rate: int = 16000, taps: int = 256, distance_m: float = 1.4,
                   azimuth_step_deg: float = 5.0, elevation_step_deg: float = 10.0) -> HrirSet:
    """The rigid sphere of Duda and Martens (1998, JASA 104(5)), radius ``D / 2``, ears at
    azimuth ``+-ear_angle_deg`` (100: a little behind the axis, their default), the source
    at ``distance_m``. Their series, summed until its terms are below 1e-12, with a bulk
    delay of ``taps // 8`` samples so that the response is causal."""
    from scipy.special import eval_legendre, spherical_jn, spherical_yn

    a = ear_distance_m / 2
    rho = distance_m / a
    els = np.arange(-40.0, 90.0 + 1e-9, elevation_step_deg)
    dirs = [(az, el) for el in els
            for az in (np.arange(-180.0, 180.0, azimuth_step_deg) if el < 90 else [0.0])]
    az, el = np.array(dirs).T
    src = unit_vectors(az, el)
    ears = unit_vectors(np.array([ear_angle_deg, -ear_angle_deg]), np.zeros(2))
    cos_t = np.clip(src @ ears.T, -1.0, 1.0)
    f = np.fft.rfftfreq(taps, 1.0 / sample_rate)
    mu = 2 * math.pi * np.maximum(f, 1.0) * a / SPEED_OF_SOUND
    H = np.zeros(cos_t.shape + f.shape, dtype=np.complex128)
    for k, m_ in enumerate(mu):
        total = np.zeros(cos_t.shape, dtype=np.complex128)
        for m in range(0, 400):
            # outgoing waves e^{i(kr - wt)}: h_m = j_m + i y_m, h'_m its derivative
            h_r = spherical_jn(m, m_ * rho) + 1j * spherical_yn(m, m_ * rho)
            dh_a = spherical_jn(m, m_, True) + 1j * spherical_yn(m, m_, True)
            term = (2 * m + 1) * eval_legendre(m, cos_t) * (h_r / dh_a)
            total += term
            if m > m_ + 5 and np.max(np.abs(term)) < 1e-12 * max(np.max(np.abs(total)), 1e-30):
                break
        # time convention e^{-iwt}: the conjugate gives numpy's e^{+iwt} spectra
        H[..., k] = np.conj(-(rho / m_) * np.exp(-1j * m_ * rho) * total)
    delay = taps // 8
    H *= np.exp(-2j * math.pi * f * delay / sample_rate)
    ir = np.fft.irfft(H, taps, axis=-1) * np.hanning(2 * taps)[taps:][None, None, :] ** 0.25
    return HrirSet(az, el, ir, sample_rate, f"sphere_D{ear_distance_m:.3f}", ear_distance_m)


def onsets(ir: np.ndarray, threshold: float = 0.15) -> np.ndarray:
    """Fractional sample where each response first reaches ``threshold`` of its peak
    magnitude (linear between samples): ``(..., taps)`` to ``(...)``."""
    mag = np.abs(ir)
    level = threshold * mag.max(-1, keepdims=True)
    i = np.argmax(mag >= level, axis=-1)
    prev = np.take_along_axis(mag, np.maximum(i - 1, 0)[..., None], -1)[..., 0]
    cur = np.take_along_axis(mag, i[..., None], -1)[..., 0]
    lv = level[..., 0]
    frac = np.where(i > 0, (lv - prev) / np.maximum(cur - prev, 1e-30), 0.0)
    return i - 1 + frac + (i == 0)


def _shift(ir: np.ndarray, shift: np.ndarray, pad: int) -> np.ndarray:
    """Delay each response by ``shift`` samples (fractional, >= 0) and lengthen it by ``pad``."""
    n = ir.shape[-1] + pad
    nfft = 2 * n
    spec = np.fft.rfft(ir, nfft, axis=-1)
    w = 2 * math.pi * np.fft.rfftfreq(nfft)
    return np.fft.irfft(spec * np.exp(-1j * w * shift[..., None]), nfft, axis=-1)[..., :n]


def interaural_delay(ir: np.ndarray, sample_rate: int, band_hz=(200.0, 1500.0)) -> np.ndarray:
    """ITD in samples, the right ear's delay minus the left's (positive when the left ear
    leads, as for a talker on the left), from the slope of the interaural phase over
    ``band_hz`` (least squares through 0, unwrapped over frequency): ``(..., 2, taps)``
    to ``(...)``."""
    nfft = 8 * ir.shape[-1]
    spec = np.fft.rfft(ir, nfft, axis=-1)
    f = np.fft.rfftfreq(nfft, 1.0 / sample_rate)
    band = (f >= band_hz[0]) & (f <= band_hz[1])
    cross = spec[..., 0, :] * np.conj(spec[..., 1, :])  # phase = w * (delay_R - delay_L)
    # unwrapped from the first bin above DC: a response's DC gain may be negative
    lo, hi = np.nonzero(band)[0][[0, -1]]
    phase = np.unwrap(np.angle(cross[..., 1: hi + 1]), axis=-1)[..., lo - 1:]
    w = 2 * math.pi * f[band] / sample_rate
    return (phase @ w) / (w @ w)


def scale_itd(hrirs: HrirSet, ear_distance_m: float) -> HrirSet:
    """The same head with its interaural delays scaled by ``ear_distance_m / D``: each
    ear is moved by half the change of its onset difference (fractional delays), the
    mean onset kept, so the spectra are the measured ones."""
    factor = ear_distance_m / hrirs.ear_distance_m
    on = onsets(hrirs.ir)
    diff = on[:, 0] - on[:, 1]
    delta = (factor - 1.0) * diff / 2
    shift = np.stack([delta, -delta], 1)
    pad = int(math.ceil(np.abs(shift).max())) + 1
    ir = _shift(hrirs.ir, shift + pad, pad)
    return replace(hrirs, ir=ir, name=f"{hrirs.name}_D{ear_distance_m:.3f}",
                   ear_distance_m=ear_distance_m)


def perturb_magnitude(hrirs: HrirSet, depth_db: float, rng: np.random.Generator,
                      knots: int = 8) -> HrirSet:
    """Each ear's magnitude response times a smooth random gain (Gaussian dB, s.d.
    ``depth_db``, at ``knots`` log-spaced frequencies from 150 Hz to Nyquist, linear in log
    frequency between them), the same for every direction, as a different pinna or
    microphone would be. Zero phase, so the interaural delays stay as they are."""
    taps = hrirs.taps
    pad = 32
    nfft = 2 * (taps + 2 * pad)
    f = np.fft.rfftfreq(nfft, 1.0 / hrirs.sample_rate)
    knot_f = np.geomspace(150.0, hrirs.sample_rate / 2, knots)
    gain_db = rng.normal(0.0, depth_db, (2, knots))
    logf = np.log(np.maximum(f, 1.0))
    gain = 10 ** (np.stack([np.interp(logf, np.log(knot_f), g) for g in gain_db]) / 20)
    spec = np.fft.rfft(hrirs.ir, nfft, axis=-1) * np.exp(-2j * math.pi * f * pad / hrirs.sample_rate)
    ir = np.fft.irfft(spec * gain[None], nfft, axis=-1)[..., : taps + 2 * pad]
    return replace(hrirs, ir=ir, name=f"{hrirs.name}_pert{depth_db:g}dB")


class HrtfTable:
    """HRTFs at any direction, for a given FFT size: the measured responses aligned to
    their onsets, interpolated bilinearly (between the two nearest elevation rings, and on
    each between the two nearest azimuths), with the onsets interpolated the same way and
    put back as a phase. At a measured direction this is that response exactly."""

    def __init__(self, hrirs: HrirSet, nfft: int):
        if nfft < 2 * hrirs.taps:
            raise ValueError(f"nfft {nfft} is shorter than twice the {hrirs.taps} taps")
        self.hrirs = hrirs
        self.nfft = nfft
        self.onset = onsets(hrirs.ir)  # (n, 2)
        w = 2 * math.pi * np.fft.rfftfreq(nfft)
        self.omega = w
        self.aligned = (np.fft.rfft(hrirs.ir, nfft, axis=-1)
                        * np.exp(1j * w * self.onset[..., None])).astype(np.complex64)
        el = np.round(hrirs.elevation_deg, 6)
        self.rings = np.unique(el)
        self._ring_idx = []
        self._ring_az = []
        for r in self.rings:
            idx = np.nonzero(el == r)[0]
            order = np.argsort(hrirs.azimuth_deg[idx])
            self._ring_idx.append(idx[order])
            self._ring_az.append(hrirs.azimuth_deg[idx[order]])

    def _ring_weights(self, ring: int, az: np.ndarray):
        idx, raz = self._ring_idx[ring], self._ring_az[ring]
        if len(idx) == 1:
            return np.stack([idx[[0] * len(az)]] * 2, 1), np.stack([np.ones_like(az), np.zeros_like(az)], 1)
        ext = np.concatenate([raz, raz[:1] + 360.0])
        a = (az - raz[0]) % 360.0 + raz[0]
        j = np.clip(np.searchsorted(ext, a, side="right") - 1, 0, len(raz) - 1)
        frac = (a - ext[j]) / (ext[j + 1] - ext[j])
        return np.stack([idx[j], idx[(j + 1) % len(idx)]], 1), np.stack([1 - frac, frac], 1)

    def weights(self, azimuth_deg: np.ndarray, elevation_deg: np.ndarray):
        """Neighbours ``(m, 4)`` and their weights ``(m, 4)`` for directions ``(m,)``
        (elevations outside the measured rings are clamped to the nearest ring)."""
        az = wrap_deg(np.atleast_1d(azimuth_deg))
        el = np.clip(np.atleast_1d(np.asarray(elevation_deg, dtype=np.float64)),
                     self.rings[0], self.rings[-1])
        lo = np.clip(np.searchsorted(self.rings, el, side="right") - 1, 0, len(self.rings) - 1)
        hi = np.minimum(lo + 1, len(self.rings) - 1)
        span = self.rings[hi] - self.rings[lo]
        t = np.where(span > 0, (el - self.rings[lo]) / np.where(span > 0, span, 1), 0.0)
        idx = np.zeros((len(az), 4), dtype=np.int64)
        wts = np.zeros((len(az), 4))
        for ring in np.unique(np.concatenate([lo, hi])):
            for col, sel, tw in ((0, lo == ring, 1 - t), (2, hi == ring, t)):
                if sel.any():
                    i, w = self._ring_weights(ring, az[sel])
                    idx[sel, col:col + 2] = i
                    wts[sel, col:col + 2] = w * tw[sel, None]
        return idx, wts

    def spectra(self, azimuth_deg, elevation_deg, delay_samples=0.0) -> np.ndarray:
        """HRTF pairs at the directions ``(m,)``, each delayed by ``delay_samples``
        ``(m,)`` (fractional): ``(m, 2, nfft // 2 + 1)`` complex64."""
        idx, wts = self.weights(azimuth_deg, elevation_deg)
        w32 = wts.astype(np.float32)
        spec = np.einsum("mk,mkef->mef", w32, self.aligned[idx])
        delay = np.einsum("mk,mke->me", wts, self.onset[idx]) + np.asarray(delay_samples)[..., None]
        return spec * np.exp(-1j * self.omega[None, None, :] * delay[..., None]).astype(np.complex64)
