"""Scenes like the paper's Table 1, drawn from a distribution and rendered into a
``torchdoa-dataset/1`` folder.

A scene is one recording: a shoebox room, a head at a fixed place that may turn (its
yaw track), one talker who speaks in turns, standing or walking on an arc around the
head anywhere on the full circle, non-speech impacts at fixed places in the room, and
the robot's own noise: servo motors on the body (neck, shoulders, hips: fixed to the
body, so they move relative to the head when it turns) in motion bursts or throughout,
a cooling fan inside the head, and diffuse room noise. Every level is set from a
signal-to-noise ratio against the talker's power at the ears during the labelled
turns. The distribution is a TOML file (``configs/simulate/*.toml``, keys as in
:data:`DEFAULTS`); the same seed gives the same dataset at the same sample rate (the
noises are drawn sample by sample, so another rate draws other scenes).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple, Union

import numpy as np
import torch

from ..io.dataset import Dataset, Labels, MotionTrack, Recording, YawTrack, write_dataset
from .hrir import (
    SPEED_OF_SOUND,
    HrirSet,
    perturb_magnitude,
    scale_itd,
    spherical_head,
    unit_vectors,
    wrap_deg,
)
from .render import Geometry, Renderer
from .room import RoomSpec, diffuse_noise
from .sources import (
    Corpus,
    fan_noise,
    impact_sound,
    loop_excerpt,
    motion_envelope,
    pink_spectrum,
    power,
    servo_noise,
)

#: Every key a scene distribution may set; ranges are ``[low, high]``, drawn uniformly.
DEFAULTS: Dict[str, dict] = {
    "dataset": {"name": "simulated", "sample_rate": 16000, "duration_s": 60.0},
    "room": {"size_min_m": [4.0, 3.5, 2.6], "size_max_m": [9.0, 7.0, 3.4], "rt60_s": [0.2, 0.7],
             "early_order": 3},
    # head variants, drawn per recording by weight: the measured HRIRs as they are, with
    # the ITD scaled to a drawn ear distance, a spherical head (Duda and Martens) of that
    # distance, or the measured ones with perturbed magnitudes
    "head": {"height_m": [1.2, 1.7], "wall_margin_m": 1.0,
             "variants": {"measured": 1.0, "itd_jitter": 0.0, "spherical": 0.0, "perturbed": 0.0},
             "ear_distance_m": [0.14, 0.22], "perturb_db": 3.0},
    # between turns a stationary talker moves to a new place with probability move_prob,
    # and a mobile one steps up to jump_deg along the arc (0: it goes on from where it
    # stopped, so a head turn's front-back evidence stays valid)
    "talker": {"distance_m": [1.0, 3.0], "elevation_deg": [-10.0, 30.0],
               "azimuth_deg": [-180.0, 180.0], "speed_deg_s": [5.0, 25.0],
               "turn_s": [1.5, 4.0], "gap_s": [0.8, 2.5], "prompt_gap_s": [0.05, 0.25],
               "level_sd_db": 2.0, "move_prob": 0.3, "jump_deg": 60.0},
    "head_turn": {"prob": 0.5, "count": [1, 3], "angle_deg": [20.0, 60.0],
                  "speed_deg_s": [30.0, 90.0], "toward_talker": 0.7, "max_yaw_deg": 90.0},
    "noise": {"room_snr_db": [20.0, 30.0], "fan_snr_db": [18.0, 30.0], "fan_prob": 0.3,
              "motor_snr_db": [0.0, 12.0], "motors": [1, 3], "burst_s": [0.8, 3.0],
              "burst_gap_s": [1.0, 6.0], "event_snr_db": [-5.0, 5.0],
              "events_per_min": [6.0, 20.0]},
    "conditions": [],
}

#: Where the robot's noise comes from, in the body frame (x forward, y left, z up, from
#: the head's centre) and, for the fan, in the head frame.
BODY_NOISE = {"neck": (-0.04, 0.0, -0.14), "left shoulder": (-0.02, 0.22, -0.28),
              "right shoulder": (-0.02, -0.22, -0.28), "hips": (-0.08, 0.0, -0.65)}
FAN_IN_HEAD = (-0.09, 0.0, 0.02)

TABLE1 = [
    {"notes": "stationary, only speech sounds", "weight": 1, "talker": "stationary"},
    {"notes": "mobile, only speech sounds", "weight": 1, "talker": "mobile"},
    {"notes": "stationary, speech and non-speech sounds", "weight": 2, "events": "separate"},
    {"notes": "stationary, simultaneous speech and non-speech sounds", "weight": 2,
     "events": "simultaneous"},
    {"notes": "stationary, simultaneous robot noise and speech", "weight": 3, "robot": "bursts"},
    {"notes": "mobile, speech and non-speech sounds", "weight": 2, "talker": "mobile",
     "events": "separate"},
    {"notes": "mobile, only speech sounds", "weight": 1, "talker": "mobile"},
    {"notes": "stationary, speech and non-speech sounds, robot motion noise throughout",
     "weight": 3, "events": "separate", "robot": "throughout"},
]
#: ``torchdoa simulate --example``: three recordings of 30 s with the shipped material,
#: one with a talker behind the head and a head turn toward it.
EXAMPLE = {
    "dataset": {"name": "simulated-example", "duration_s": 30.0},
    "head_turn": {"toward_talker": 1.0, "count": [1, 1], "angle_deg": [30.0, 45.0]},
    "conditions": [
        {"notes": "stationary talker behind the head, the head turns toward it", "weight": 1,
         "azimuth_deg": [110.0, 160.0], "head_turn": True},
        {"notes": "mobile, speech and non-speech sounds", "weight": 2, "talker": "mobile",
         "events": "separate", "azimuth_deg": [-80.0, 80.0], "head_turn": False},
        {"notes": "stationary, simultaneous robot noise and speech", "weight": 3, "robot": "bursts",
         "azimuth_deg": [-80.0, 80.0], "head_turn": False},
    ],
}
CONDITION_KEYS = {"notes": "", "weight": 1, "split": "train", "talker": "stationary",
                  "events": "none", "robot": "none", "head_turn": None, "azimuth_deg": None}


class ConfigError(ValueError):
    """A scene distribution names an unknown key or a value of the wrong kind."""


def _merge(base: dict, over: dict, where: str) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if k not in base:
            raise ConfigError(f"{where}: unknown key {k!r} (known: {', '.join(base)})")
        if isinstance(base[k], dict) and k != "variants":
            if not isinstance(v, dict):
                raise ConfigError(f"{where}.{k}: expected a table")
            out[k] = _merge(base[k], v, f"{where}.{k}")
        elif k == "variants":
            bad = set(v) - set(base[k])
            if bad:
                raise ConfigError(f"{where}.variants: unknown {sorted(bad)} (known: {list(base[k])})")
            out[k] = {name: float(v.get(name, 0.0)) for name in base[k]}
        else:
            out[k] = v
    return out


@dataclass
class SceneConfig:
    """A scene distribution: the sections of :data:`DEFAULTS`, merged with a TOML file.
    ``conditions`` cycle over the recordings (the paper's Table 1 when none are given)."""

    sections: dict

    @classmethod
    def from_dict(cls, data: dict, where: str = "config") -> SceneConfig:
        merged = _merge(DEFAULTS, data, where)
        conds = merged["conditions"] or TABLE1
        out = []
        for i, c in enumerate(conds):
            bad = set(c) - set(CONDITION_KEYS)
            if bad:
                raise ConfigError(f"{where}.conditions[{i}]: unknown {sorted(bad)}")
            full = {**CONDITION_KEYS, **c}
            for key, allowed in (("talker", ("stationary", "mobile")),
                                 ("events", ("none", "separate", "simultaneous")),
                                 ("robot", ("none", "bursts", "throughout")),
                                 ("split", ("train", "test"))):
                if full[key] not in allowed:
                    raise ConfigError(f"{where}.conditions[{i}].{key}: {full[key]!r} is not one of {allowed}")
            out.append(full)
        merged["conditions"] = out
        if sum(merged["head"]["variants"].values()) <= 0:
            raise ConfigError(f"{where}.head.variants: no variant has a positive weight")
        return cls(merged)

    @classmethod
    def from_toml(cls, path: Union[str, Path]) -> SceneConfig:
        import tomllib

        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: {exc}") from exc
        return cls.from_dict(data, str(path))

    def __getitem__(self, key):
        return self.sections[key]


@dataclass
class Material:
    """What scenes are made of: the measured head, the talkers (one corpus each; a
    recording draws one), and optional noise clips for the body's motors (synthetic
    servos when there are none)."""

    hrirs: HrirSet
    speech: List[Corpus]
    noise: List[np.ndarray] = field(default_factory=list)


@dataclass
class Simulated:
    """One rendered scene: the recording, its motor activity knots (``REC.motion.csv``),
    each component at the ears ``(2, time)`` (``talker``, ``room``, ``fan``, ``motors``,
    ``events``), the masks their levels were set on, the talker's geometry as the
    renderer used it, and its turns ``[(start, end, distance)]`` (emission time)."""

    recording: Recording
    motion: List[Tuple[float, float]]
    components: Dict[str, np.ndarray]
    speech_mask: np.ndarray
    motion_mask: np.ndarray
    talker: Geometry
    turns: list
    #: ``(speech power, gain)``: the talker's power over its speech, which every noise's
    #: level is set against, and the gain that puts the mix's peak at 0.5; a re-render
    #: with other yaw knots (:func:`simulate_recording`'s ``levels``) keeps them
    levels: Tuple[float, float] = (1.0, 1.0)
    #: the head's yaw knots ``(knots, 2)`` (s, deg) the scene was rendered with
    yaw_knots: Optional[np.ndarray] = None


def _u(rng, lo_hi) -> float:
    lo, hi = lo_hi
    return float(rng.uniform(lo, hi))


def _interp_knots(knots: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear between the rows ``(time, values...)`` of ``knots``, constant outside."""
    return np.stack([np.interp(t, knots[:, 0], knots[:, j]) for j in range(1, knots.shape[1])], 1)


def _max_distance(room: RoomSpec, head: np.ndarray, direction: np.ndarray, margin: float = 0.3) -> float:
    size = np.asarray(room.size_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(direction > 0, (size - margin - head) / direction, np.inf)
        t_lo = np.where(direction < 0, (margin - head) / direction, np.inf)
    return float(min(t_hi.min(), t_lo.min()))


def draw_head(cfg: SceneConfig, material: Material, rng: np.random.Generator) -> Tuple[HrirSet, str]:
    """The head of one recording and a note on it."""
    variants = cfg["head"]["variants"]
    names = list(variants)
    w = np.array([variants[n] for n in names])
    kind = names[int(rng.choice(len(names), p=w / w.sum()))]
    base = material.hrirs
    if kind == "measured":
        return base, f"head {base.name}"
    d = _u(rng, cfg["head"]["ear_distance_m"])
    if kind == "itd_jitter":
        return scale_itd(base, d), f"head {base.name} with its ITD scaled to D = {d:.3f} m"
    if kind == "spherical":
        note = f"head spherical (Duda-Martens), D = {d:.3f} m"
        return spherical_head(d, sample_rate=base.sample_rate), note
    depth = cfg["head"]["perturb_db"]
    return perturb_magnitude(base, depth, rng), f"head {base.name}, magnitudes perturbed by {depth:g} dB s.d."


def draw_room(cfg: SceneConfig, rng: np.random.Generator) -> Tuple[RoomSpec, np.ndarray]:
    """A room and the head's place in it (at least ``wall_margin_m`` from the walls)."""
    c = cfg["room"]
    size = tuple(float(rng.uniform(a, b)) for a, b in zip(c["size_min_m"], c["size_max_m"], strict=True))
    room = RoomSpec(size, _u(rng, c["rt60_s"]), int(c["early_order"]))
    m = cfg["head"]["wall_margin_m"]
    head = np.array([rng.uniform(min(m, s / 2), max(s - m, s / 2)) for s in size[:2]]
                    + [min(_u(rng, cfg["head"]["height_m"]), size[2] - 0.4)])
    return room, head


def draw_yaw(cfg: SceneConfig, cond: dict, duration: float, talker_az: callable,
             rng: np.random.Generator) -> np.ndarray:
    """Yaw knots ``(knots, 2)`` (time s, deg): head turns at random times in the first
    60 % of the recording, toward the talker with probability ``toward_talker``."""
    c = cfg["head_turn"]
    turns = cond["head_turn"]
    if turns is None:
        turns = rng.random() < c["prob"]
    knots = [(0.0, 0.0)]
    if not turns:
        return np.array(knots)
    n = int(rng.integers(c["count"][0], c["count"][1] + 1))
    starts = np.sort(rng.uniform(0.1, 0.6, n)) * duration
    yaw = 0.0
    for s in starts:
        if s <= knots[-1][0] + 0.5:
            continue
        angle = _u(rng, c["angle_deg"])
        rel = float(wrap_deg(talker_az(np.array([s]))[0] - yaw))
        sign = np.sign(rel) if rng.random() < c["toward_talker"] and rel != 0 else rng.choice([-1.0, 1.0])
        target = float(np.clip(yaw + sign * angle, -c["max_yaw_deg"], c["max_yaw_deg"]))
        dur = abs(target - yaw) / _u(rng, c["speed_deg_s"])
        if dur <= 0 or s + dur > duration:
            continue
        knots += [(s, yaw), (s + dur, target)]
        yaw = target
    return np.array(knots)


def draw_talker(cfg: SceneConfig, cond: dict, room: RoomSpec, head: np.ndarray, duration: float,
                speech: Corpus, rng: np.random.Generator):
    """The talker's dry signal ``(time,)``, its turns ``[(start, end, distance)]`` (s,
    emission time) and its track knots ``(knots, 4)``: time, world azimuth (unwrapped
    deg), distance (m), elevation (deg). During a turn a mobile talker walks along the
    arc around the head; between turns a talker may move anywhere (unlabelled)."""
    c = cfg["talker"]
    fs = cfg["dataset"]["sample_rate"]
    n = int(round(duration * fs))
    dry = np.zeros(n, dtype=np.float32)
    az_range = cond["azimuth_deg"] or c["azimuth_deg"]
    turns, knots, prompts = [], [], []

    def place(az):
        el = _u(rng, c["elevation_deg"])
        u = unit_vectors(np.array([az]), np.array([el]))[0]
        r = min(_u(rng, c["distance_m"]), _max_distance(room, head, u))
        return max(r, 0.5), el

    az = _u(rng, az_range)
    r, el = place(az)
    t = _u(rng, c["gap_s"]) / 2
    knots.append((0.0, az, r, el))
    while True:
        target = _u(rng, c["turn_s"])
        pieces, length = [], 0.0
        while length < target:
            name, x = speech.draw(rng, 0.4, c["turn_s"][1])
            prompts.append(name)
            if pieces:
                gap = np.zeros(int(_u(rng, c["prompt_gap_s"]) * fs), np.float32)
                pieces.append(gap)
                length += len(gap) / fs
            pieces.append(x)
            length += len(x) / fs
        seg = np.concatenate(pieces) * 10 ** (rng.normal(0, c["level_sd_db"]) / 20)
        seg /= max(np.sqrt(np.mean(seg ** 2)), 1e-9)
        if t + len(seg) / fs > duration - 0.3:
            break
        if turns and rng.random() < (1.0 if cond["talker"] == "mobile" else c["move_prob"]):
            new_az = _u(rng, az_range) if cond["talker"] == "stationary" else \
                az + rng.uniform(-c["jump_deg"], c["jump_deg"])
            if az_range[1] - az_range[0] < 360:
                new_az = float(np.clip(wrap_deg(new_az), *az_range))
            az = az + float(wrap_deg(new_az - az))
            r, el = place(az)
            knots.append((t - 0.05, az, r, el))
        i0 = int(t * fs)
        dry[i0: i0 + len(seg)] = seg
        end = t + len(seg) / fs
        step = 0.0
        if cond["talker"] == "mobile":
            step = rng.choice([-1.0, 1.0]) * _u(rng, c["speed_deg_s"]) * (end - t)
            if az_range[1] - az_range[0] < 360:
                step = float(np.clip(az + step, *az_range) - az)
        # the whole arc of the turn stays inside the room
        arc = unit_vectors(az + np.linspace(0, step, 16), np.full(16, el))
        r = max(min(r, min(_max_distance(room, head, u) for u in arc)), 0.3)
        knots.append((t, az, r, el))
        az += step
        knots.append((end, az, r, el))
        turns.append((t, end, r))
        t = end + _u(rng, c["gap_s"])
    if not turns:
        raise ValueError(f"no speech turn fits in {duration} s")
    knots.append((duration + 1.0, az, r, el))
    return dry, turns, np.array(knots), prompts


def label_rows(turns, talker_az, yaw_knots: np.ndarray) -> List[List[float]]:
    """Label rows for the turns, in audio time (emission plus the direct path's delay),
    with the direction of the moment of emission; each turn split at the yaw track's
    knots and where the relative azimuth crosses +-180, so that inside a row it is
    linear and stays in ``[-180, 180)``."""
    rows = []
    for start, end, dist in turns:
        delay = dist / SPEED_OF_SOUND
        a0, a1 = start + delay, end + delay
        cuts = [a0] + [float(k) + delay for k in yaw_knots[:, 0] if a0 < k + delay < a1] + [a1]

        def rel(t, delay=delay):
            # the geometry of the moment of emission, as the renderer's blocks use it
            te = t - delay
            return float(talker_az(np.array([te]))[0] - np.interp(te, yaw_knots[:, 0], yaw_knots[:, 1]))

        for s, e in zip(cuts[:-1], cuts[1:], strict=True):
            r0, r1 = rel(s), rel(e)
            # where the unwrapped relative azimuth crosses an odd multiple of 180
            k0, k1 = math.floor((r0 + 180) / 360), math.floor((r1 + 180) / 360)
            pts = [(s, r0)]
            for k in range(min(k0, k1) + 1, max(k0, k1) + 1):
                b = 360.0 * k - 180.0
                tb = s + (b - r0) / (r1 - r0) * (e - s)
                pts.append((tb, b))
            pts.append((e, r1))
            for (ts, rs), (te, re) in zip(pts[:-1], pts[1:], strict=True):
                if te - ts < 1e-3:
                    continue
                mid = 0.5 * (rs + re)
                shift = 360.0 * math.floor((mid + 180) / 360)
                ws, we = rs - shift, re - shift
                rows.append([round(ts, 4), round(te, 4), _label_deg(ws), _label_deg(we)])
    return rows


def _label_deg(a: float) -> float:
    """Round to 0.01 deg inside ``[-180, 180)`` (a row ending on +180 ends just below)."""
    return min(max(round(a, 2), -180.0), 179.99)


def _scale_to(x: np.ndarray, ref_power: float, snr_db: float, mask=None) -> np.ndarray:
    p = power(x, mask)
    return x if p <= 0 else x * math.sqrt(ref_power / (p * 10 ** (snr_db / 10)))


def simulate_recording(cfg: SceneConfig, material: Material, index: int, seed: int,
                       rec_id: Optional[str] = None, yaw_knots: Optional[np.ndarray] = None,
                       levels: Optional[Tuple[float, float]] = None) -> Simulated:
    """Draw and render scene ``index`` of the dataset for ``seed``.

    ``yaw_knots`` ``(knots, 2)`` (s, deg): the head's yaw instead of the drawn one, every
    other draw the same (the yaw is still drawn, so the draws after it do not move), and
    ``levels``: a :attr:`Simulated.levels` to keep instead of measuring them on this
    render, so that a head turn added late changes nothing before it but the audio the
    turn itself changes (:mod:`torchdoa.experiments.closed_loop`)."""
    rng = np.random.default_rng([seed, index])
    torch.manual_seed(int(rng.integers(2 ** 31)))
    cond = cfg["conditions"][index % len(cfg["conditions"])]
    fs = int(cfg["dataset"]["sample_rate"])
    duration = float(cfg["dataset"]["duration_s"])
    n = int(round(duration * fs))
    hrirs, head_note = draw_head(cfg, material, rng)
    room, head = draw_room(cfg, rng)
    talker = material.speech[int(rng.integers(len(material.speech)))]
    dry, turns, tk, prompts = draw_talker(cfg, cond, room, head, duration, talker, rng)

    def talker_az(t):
        return np.interp(t, tk[:, 0], tk[:, 1])

    drawn = draw_yaw(cfg, cond, duration, talker_az, rng)
    yaw_knots = drawn if yaw_knots is None else np.asarray(yaw_knots, dtype=np.float64).reshape(-1, 2)

    def yaw(t):
        return np.interp(t, yaw_knots[:, 0], yaw_knots[:, 1])

    size = np.asarray(room.size_m)

    def talker_pos(t):
        az, r, el = _interp_knots(tk, t).T
        # walking between turns (unlabelled) may cut a corner: keep to the room
        return np.clip(head[None] + r[:, None] * unit_vectors(az, el), 0.2, size - 0.2)

    renderer = Renderer(hrirs, room, fs, rng)
    comps: Dict[str, np.ndarray] = {}
    talker_geometry = Geometry(talker_pos, head, yaw)
    comps["talker"] = renderer.render(dry, talker_geometry)
    rows = label_rows(turns, talker_az, yaw_knots)
    labels = Labels.from_rows(rows)
    speech = np.zeros(n, dtype=bool)
    for s, e, *_ in rows:
        speech[int(s * fs): int(e * fs)] = True
    p_speech = power(comps["talker"], speech) if levels is None else float(levels[0])
    nc = cfg["noise"]
    notes_noise = []
    # diffuse room noise
    room_noise = diffuse_noise(n, hrirs, rng, pink_spectrum(n, fs))
    snr = _u(rng, nc["room_snr_db"])
    comps["room"] = _scale_to(room_noise, p_speech, snr)
    notes_noise.append(f"room noise {snr:.1f} dB")
    # the robot: fan inside the head, motors on the body
    robot = cond["robot"]
    if robot != "none" or rng.random() < nc["fan_prob"]:
        fan_pos = np.asarray(FAN_IN_HEAD)

        def fan_world(tt):
            a = np.radians(yaw(tt))
            x, y, z = fan_pos
            return head[None] + np.stack([x * np.cos(a) - y * np.sin(a), x * np.sin(a) + y * np.cos(a),
                                          np.full_like(a, z)], 1)

        fan = renderer.render(fan_noise(n, fs, rng), Geometry(fan_world, head, yaw), direct_only=True)
        snr = _u(rng, nc["fan_snr_db"])
        comps["fan"] = _scale_to(fan, p_speech, snr)
        notes_noise.append(f"cooling fan in the head {snr:.1f} dB")
    env, motion = motion_envelope(duration, fs, rng, robot, nc["burst_s"], nc["burst_gap_s"])
    moving = env > 0.5
    if robot != "none":
        k = int(rng.integers(nc["motors"][0], nc["motors"][1] + 1))
        names = list(rng.choice(list(BODY_NOISE), size=min(k, len(BODY_NOISE)), replace=False))
        motors = np.zeros((2, n), dtype=np.float32)
        for name in names:
            at = head + np.asarray(BODY_NOISE[name])
            if material.noise:
                clip = material.noise[int(rng.integers(len(material.noise)))]
                sig = loop_excerpt(clip, n, rng) * env
            else:
                sig = servo_noise(env, fs, rng)
            sig = sig / max(np.sqrt(power(sig, moving)), 1e-12)
            motors += renderer.render(sig, Geometry(lambda tt, p=at: np.repeat(p[None], len(tt), 0),
                                                    head, yaw), direct_only=True)
        snr = _u(rng, nc["motor_snr_db"])
        comps["motors"] = _scale_to(motors, p_speech, snr, moving)
        src = "noise clips" if material.noise else "synthetic servos"
        notes_noise.append(f"robot motion {snr:.1f} dB ({robot}; {', '.join(names)}; {src})")
    if cond["events"] != "none":
        events = np.zeros((2, n), dtype=np.float32)
        count = int(round(_u(rng, nc["events_per_min"]) * duration / 60))
        placed = 0
        for _ in range(count * 20):
            if placed >= count:
                break
            x = impact_sound(fs, rng)
            t0 = float(rng.uniform(0, duration - len(x) / fs - 0.5))
            i0 = int(t0 * fs)
            if cond["events"] == "separate" and speech[max(i0 - fs // 5, 0): i0 + len(x) + fs // 5].any():
                continue
            pos = np.array([rng.uniform(0.3, size[0] - 0.3), rng.uniform(0.3, size[1] - 0.3),
                            rng.uniform(0.05, 1.0)])
            if np.linalg.norm(pos - head) < 0.8:
                continue
            # room for the reverberation after the impact
            x = np.concatenate([x, np.zeros(int(1.2 * room.rt60_s * fs) + 256, np.float32)])
            y = renderer.render(x, Geometry(lambda tt, p=pos: np.repeat(p[None], len(tt), 0), head, yaw),
                                start_s=t0)
            snr = _u(rng, nc["event_snr_db"])
            y = _scale_to(y, p_speech, snr)
            end = min(i0 + y.shape[1], n)
            events[:, i0:end] += y[:, : end - i0]
            placed += 1
        comps["events"] = events
        notes_noise.append(f"{placed} non-speech events ({cond['events']}), {nc['event_snr_db'][0]:g}.."
                           f"{nc['event_snr_db'][1]:g} dB")
    mix = sum(comps.values())
    noise = mix - comps["talker"]
    overall = 10 * math.log10(p_speech / max(power(noise, speech), 1e-30))
    peak = float(np.abs(mix).max())
    gain = (0.5 / peak if peak > 0 else 1.0) if levels is None else float(levels[1])
    comps = {k: v * gain for k, v in comps.items()}
    mix = mix * gain
    rel = labels.azimuth_start_deg.numpy()
    behind = int(np.sum(np.abs(rel) > 90))
    yaw_note = ("head still" if len(yaw_knots) == 1 else
                f"{(len(yaw_knots) - 1) // 2} head turns, yaw {yaw_knots[:, 1].min():.0f}.."
                f"{yaw_knots[:, 1].max():.0f} deg")
    x_, y_, z_ = room.size_m
    notes = (f"{cond['notes']}; simulated; talker {talker.name} ({len(turns)} turns, "
             f"{len(rows)} label rows, {behind} starting behind the head, relative azimuth "
             f"{rel.min():.0f}..{rel.max():.0f} deg); {head_note}; {yaw_note}; room {x_:.1f}x{y_:.1f}x"
             f"{z_:.1f} m, RT60 {room.rt60_s:.2f} s; speech/noise SNR {overall:.1f} dB ("
             + "; ".join(notes_noise) + ")")
    yaw_track = None
    if len(yaw_knots) > 1:
        yaw_track = YawTrack(torch.tensor(yaw_knots[:, 0]), torch.tensor(yaw_knots[:, 1]))
    motion_track = None
    if robot != "none":
        kt, kv = np.array(motion).T
        motion_track = MotionTrack(torch.tensor(kt), torch.tensor(kv))
    rec = Recording(rec_id or f"s{index + 1:03d}", torch.from_numpy(mix.astype(np.float32)), fs, labels,
                    cond["split"], float(cond["weight"]), notes, yaw_track, motion_track)
    return Simulated(rec, motion, comps, speech, moving, talker_geometry, turns, (p_speech, gain), yaw_knots)


def simulate_dataset(cfg: SceneConfig, material: Material, scenes: int, seed: int,
                     out: Union[str, Path], progress: bool = True,
                     scene: Optional[Callable[[SceneConfig, Material, int, int], Simulated]] = None
                     ) -> Dataset:
    """Render ``scenes`` recordings and write them to ``out`` as a dataset (with
    ``REC.yaw.csv`` where the head turns and ``REC.motion.csv`` where the robot moves).
    ``scene``: what renders scene ``index`` of ``seed``, ``scene(cfg, material, index,
    seed)``, instead of :func:`simulate_recording`; e.g. a closed loop in which the head
    makes the turns a tracker asks for
    (:func:`torchdoa.experiments.closed_loop.follow_turn_requests`)."""
    from tqdm.auto import tqdm

    render = simulate_recording if scene is None else scene
    recs = [render(cfg, material, i, seed).recording
            for i in tqdm(range(scenes), desc="simulate", unit="scene", disable=not progress)]
    ds = Dataset(cfg["dataset"]["name"], int(cfg["dataset"]["sample_rate"]), recs,
                 material.hrirs.ear_distance_m)
    write_dataset(ds, out)
    return ds


def material_dir() -> Path:
    """The material shipped for ``--example``: the MIT KEMAR SOFA file and two talkers."""
    return Path(__file__).parents[1] / "data" / "simulate"


def load_material(hrir: Union[str, Path, None] = None, speech: Union[str, Path, None] = None,
                  noise: Union[str, Path, None] = None, sample_rate: int = 16000) -> Material:
    """The HRIRs of the SOFA file ``hrir``, the talkers of ``speech`` (see
    :func:`~torchdoa.simulation.sources.talkers`) and the noise clips of ``noise`` (a
    folder of audio, or a labelled dataset whose label gaps are cut out); what is not
    given comes from the shipped example material (no noise clips: synthetic servos)."""
    from .hrir import read_sofa
    from .sources import noise_clips, talkers

    base = material_dir()
    hrirs = read_sofa(hrir or base / "MIT_KEMAR_normal_pinna.sofa", sample_rate)
    voices = talkers(speech or base / "speech", sample_rate)
    clips = noise_clips(noise, sample_rate) if noise else []
    return Material(hrirs, voices, clips)
