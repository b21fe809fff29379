"""A closed loop between the talker tracker and a simulated head: the scene re-rendered
after each head turn the tracker asks for (its ``turn_request_deg``).

The scenes of :mod:`torchdoa.simulation.scene` turn the head on a script, so the tracker's
turn request is never acted on. Here a robot's head controller is put in the loop: run the
pipeline and tracker over the scene, find the first request standing once the scripted
first turn is over (while the head stands still, and with room before the next scripted
turn), turn the head by the requested angle ``reaction_s`` later, and render the scene
again with that yaw; repeat. Everything but the yaw is drawn as before, and the levels are
kept (:attr:`~torchdoa.simulation.scene.Simulated.levels`), so what the turn changes is
the audio from the turn on.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import torch

from ..core.pipeline import Pipeline
from ..core.tracking import recording_track
from ..functional.metrics import first_turn_s
from ..simulation.scene import Material, SceneConfig, Simulated, simulate_recording

#: what precedes the list of the turns made in a recording's notes
ASKED_NOTE = "head turns the tracker asked for:"


@dataclass
class HonouredTurn:
    """A head turn the tracker asked for and the simulated head made: the time of the
    frame whose request it acted on, the turn's start and end (s) and its angle (deg, +
    to the left)."""

    request_s: float
    start_s: float
    end_s: float
    angle_deg: float


def head_still(knots: np.ndarray, start_s: float, end_s: float) -> bool:
    """Whether the yaw knots ``(knots, 2)`` (s, deg; linear between them, constant outside)
    hold the head still over ``[start_s, end_s]``."""
    t, y = knots[:, 0], knots[:, 1]
    ends = np.interp([start_s, end_s], t, y)
    inside = (t > start_s) & (t < end_s)
    return bool(ends[0] == ends[1] and np.all(y[inside] == ends[0]))


def insert_turn(knots: np.ndarray, start_s: float, angle_deg: float, speed_deg_s: float) -> np.ndarray:
    """The yaw knots ``(knots, 2)`` with a turn of ``angle_deg`` from ``start_s`` (the head
    still there) at ``speed_deg_s``; every later knot is moved by the angle, so a scripted
    turn after it turns by its own angle from where this one left the head: ``(knots', 2)``."""
    if not speed_deg_s > 0 or angle_deg == 0:
        raise ValueError(f"insert_turn: a turn needs a positive speed and an angle, got "
                         f"{speed_deg_s} deg/s, {angle_deg} deg")
    end_s = start_s + abs(angle_deg) / speed_deg_s
    t = knots[:, 0]
    if np.any((t > start_s) & (t <= end_s)):
        raise ValueError(f"insert_turn: the head is already turning within {start_s:.2f}-{end_s:.2f} s")
    y0 = float(np.interp(start_s, t, knots[:, 1]))
    before = knots[t < start_s]
    after = knots[t > end_s] + np.array([0.0, angle_deg])
    return np.concatenate([before, [[start_s, y0], [end_s, y0 + angle_deg]], after])


def next_request(times: np.ndarray, request_deg: np.ndarray, knots: np.ndarray, since_s: float,
                 reaction_s: float, speed_deg_s: float, duration_s: float,
                 clear_s: float = 0.5) -> Optional[HonouredTurn]:
    """The first frame at or after ``since_s`` whose ``request_deg`` (``(frames,)``, the
    tracker's ``turn_request_deg``) is not 0 and that a head can act on: still from the
    frame to ``clear_s`` after the turn, which starts ``reaction_s`` after the frame and
    ends within the recording. None when there is none."""
    for i in np.nonzero((times >= since_s) & (request_deg != 0))[0]:
        start = float(times[i]) + reaction_s
        end = start + abs(float(request_deg[i])) / speed_deg_s
        if end + clear_s > duration_s:
            return None
        if head_still(knots, float(times[i]), end + clear_s):
            return HonouredTurn(float(times[i]), start, end, float(request_deg[i]))
    return None


def first_turn(knots: np.ndarray, min_deg: float = 30.0) -> Tuple[float, float]:
    """When the first scripted turn of ``min_deg`` or more ends (s), and its mean speed
    (deg/s), from the yaw knots ``(knots, 2)``; NaN, NaN without one."""
    start, end = first_turn_s(torch.from_numpy(knots[:, 0]), torch.from_numpy(knots[:, 1]), min_deg)
    if not math.isfinite(end):
        return math.nan, math.nan
    y = np.interp([start, end], knots[:, 0], knots[:, 1])
    return end, float(abs(y[1] - y[0]) / (end - start))


def turns_in_notes(notes: str) -> List[Tuple[float, float]]:
    """The ``(angle deg, start s)`` of the turns :func:`follow_turn_requests` made, read
    back from a recording's notes, where it lists them; [] where it made none."""
    listed = notes.split(ASKED_NOTE)
    if len(listed) < 2:
        return []
    return [(float(a), float(t)) for a, t in re.findall(r"([+-]\d+) deg at ([\d.]+) s", listed[1])]


def follow_turn_requests(cfg: SceneConfig, material: Material, index: int, seed: int, params,
                         reaction_s: float = 0.5, refractory_s: float = 2.0, max_turns: int = 3,
                         rec_id: Optional[str] = None, min_deg: float = 30.0
                         ) -> Tuple[Simulated, List[HonouredTurn]]:
    """Scene ``index`` of ``seed`` (:func:`~torchdoa.simulation.scene.simulate_recording`)
    with the head turning as the tracker of ``params`` (a
    :class:`~torchdoa.io.config.Params` with the ear distance set) asks, after the
    scripted first turn of ``min_deg``: up to ``max_turns`` turns, each ``reaction_s``
    after the frame that asked, at the first turn's speed, and the next looked for
    ``refractory_s`` after the last ended (the tracker needs frames at the new yaw). The
    scene as rendered last, and the turns made. A scene without a first turn is the
    scripted one."""
    if reaction_s < 0 or refractory_s < 0 or max_turns < 0:
        raise ValueError("follow_turn_requests: reaction_s, refractory_s and max_turns must be >= 0")
    sim = simulate_recording(cfg, material, index, seed, rec_id)
    knots = sim.yaw_knots
    since, speed = first_turn(knots, min_deg)
    if not math.isfinite(speed):
        return sim, []
    duration = sim.recording.duration_s
    pipe = Pipeline(params, sim.recording.sample_rate)
    honoured: List[HonouredTurn] = []
    while len(honoured) < max_turns:
        track = pipe.estimate(sim.recording.audio)
        cols = recording_track(track, sim.recording, params)
        turn = next_request(track.times.double().numpy(), cols[:, 5].numpy(), knots, since, reaction_s,
                            speed, duration)
        if turn is None:
            break
        knots = insert_turn(knots, turn.start_s, turn.angle_deg, speed)
        honoured.append(turn)
        sim = simulate_recording(cfg, material, index, seed, rec_id, yaw_knots=knots, levels=sim.levels)
        since = turn.end_s + refractory_s
    if honoured:
        asked = ", ".join(f"{h.angle_deg:+.0f} deg at {h.start_s:.1f} s" for h in honoured)
        sim.recording.notes += f"; {ASKED_NOTE} {asked}"
    return sim, honoured
