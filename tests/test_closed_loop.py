"""The closed loop between the tracker and a simulated head (``simulate --follow-turns``)."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchdoa.experiments.closed_loop import head_still, insert_turn, next_request, turns_in_notes

CONFIG = Path(__file__).parents[1] / "configs" / "robot_track.toml"
KNOTS = np.array([[0.0, 0.0], [5.0, 0.0], [6.0, 30.0], [20.0, 30.0], [21.0, 0.0]])


def test_head_still_and_an_inserted_turn_by_hand():
    assert head_still(KNOTS, 6.0, 19.9)
    assert not head_still(KNOTS, 4.0, 5.5)  # the scripted turn 5-6 s
    assert not head_still(KNOTS, 19.0, 20.5)
    assert head_still(KNOTS, 22.0, 40.0)  # constant after the last knot
    got = insert_turn(KNOTS, 10.0, -20.0, 40.0)
    # the turn 10-10.5 s, and the scripted turn after it moves by its own -30 from 10 deg
    want = np.array([[0.0, 0.0], [5.0, 0.0], [6.0, 30.0], [10.0, 30.0], [10.5, 10.0], [20.0, 10.0],
                     [21.0, -20.0]])
    np.testing.assert_allclose(got, want)
    with pytest.raises(ValueError, match="already turning"):
        insert_turn(KNOTS, 19.8, 20.0, 40.0)
    with pytest.raises(ValueError, match="positive speed"):
        insert_turn(KNOTS, 10.0, 20.0, 0.0)


def test_the_first_request_a_still_head_can_act_on():
    times = np.arange(0.0, 30.0, 0.5)
    req = np.zeros_like(times)
    req[[4, 14, 36, 38]] = [20.0, -20.0, 20.0, 20.0]  # at 2, 7, 18 and 19 s
    # from 6 s on: 7 s is the first; its turn 7.5-8 s, the head still from 7 to 8.5 s
    got = next_request(times, req, KNOTS, 6.0, 0.5, 40.0, 30.0)
    assert (got.request_s, got.start_s, got.end_s, got.angle_deg) == (7.0, 7.5, 8.0, -20.0)
    # from 8 s on: 18 s would turn 18.5-19, then 0.5 s clear up to 19.5 (still, the scripted
    # turn starts at 20); 19 s would run into it
    assert next_request(times, req, KNOTS, 8.0, 0.5, 40.0, 30.0).request_s == 18.0
    assert next_request(times, req, KNOTS, 18.5, 0.5, 40.0, 30.0) is None
    # no room before the recording ends
    assert next_request(times, req, KNOTS, 6.0, 0.5, 40.0, 7.9) is None


@pytest.fixture(scope="module")
def example_loop():
    from torchdoa.experiments.closed_loop import follow_turn_requests
    from torchdoa.io.config import load_params
    from torchdoa.simulation.scene import EXAMPLE, SceneConfig, load_material, simulate_recording

    cfg = SceneConfig.from_dict(EXAMPLE, "example")
    material = load_material()
    params = load_params(CONFIG).replace(ear_distance_m=material.hrirs.ear_distance_m)
    scripted = simulate_recording(cfg, material, 0, 0)
    looped, turns = follow_turn_requests(cfg, material, 0, 0, params, max_turns=1)
    return scripted, looped, turns, params


def test_the_loop_turns_the_head_where_the_tracker_asked_and_changes_nothing_before(example_loop):
    """The example's first scene (a talker behind the head, one scripted turn) with
    ``configs/robot_track.toml``'s tracker: it asks for a turn after the scripted one,
    and the re-rendered scene has that turn, nearly the same audio before it, the
    talker's labels turned by it, and, run again over the new audio, the same request at
    the same frame."""
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track

    scripted, looped, turns, params = example_loop
    assert len(turns) == 1
    first = turns[0]
    assert first.start_s == pytest.approx(first.request_s + 0.5)
    assert abs(first.angle_deg) == 20.0
    yaw = looped.recording.yaw
    before = float(scripted.recording.yaw.at(torch.tensor([first.start_s], dtype=torch.float64))[0])
    after = float(yaw.at(torch.tensor([first.end_s], dtype=torch.float64))[0])
    assert after - before == pytest.approx(first.angle_deg)
    n0 = int((first.start_s - 0.1) * looped.recording.sample_rate)
    a, b = scripted.recording.audio, looped.recording.audio
    # before the turn, only the talker's diffuse tail moves: its level follows the mean
    # direct-path delay over the renderer's distinct head-relative positions, which the
    # new turn adds to (a hundredth of the peak at most; 4e-5 of it in this scene)
    peak = float(a.abs().max())
    assert float((a[:, :n0] - b[:, :n0]).abs().max()) < 1e-2 * peak
    assert float((a[:, n0:] - b[:, n0:]).abs().max()) > 0.1 * peak
    # a talker standing still: every row after the turn is the scripted one minus its angle
    lab0, lab1 = scripted.recording.labels, looped.recording.labels
    # (the labels split a row where the head turns, so the rows after it are matched by start)
    later = lab0.start_s > first.end_s
    match = torch.searchsorted(lab1.start_s, lab0.start_s[later])
    assert bool(later.any()) and torch.equal(lab1.start_s[match], lab0.start_s[later])
    turned = lab1.azimuth_start_deg[match] - lab0.azimuth_start_deg[later]
    got = torch.remainder(turned + 180.0, 360.0) - 180.0
    torch.testing.assert_close(got, torch.full_like(got, -first.angle_deg), atol=0.02, rtol=0)
    track = Pipeline(params, looped.recording.sample_rate).estimate(looped.recording.audio)
    cols = recording_track(track, looped.recording, params)
    i = int(torch.argmin((track.times.double() - first.request_s).abs()))
    assert float(track.times[i]) == pytest.approx(first.request_s, abs=1e-6)
    assert float(cols[i, 5]) == first.angle_deg
    assert "head turns the tracker asked for" in looped.recording.notes
    assert turns_in_notes(looped.recording.notes) == [(first.angle_deg, round(first.start_s, 1))]
    assert turns_in_notes(scripted.recording.notes) == []


def test_simulate_follow_turns_writes_the_looped_yaw(tmp_path, example_loop):
    """``simulate --example --follow-turns CONFIG --max-turns 1`` writes the loop's yaw track."""
    from torchdoa.io.dataset import load_dataset

    _, looped, turns, _ = example_loop
    config = CONFIG
    out = tmp_path / "loop"
    done = subprocess.run([sys.executable, "-m", "torchdoa", "simulate", "--example", "--seed", "0",
                           "--follow-turns", str(config), "--max-turns", "1", "-o", str(out),
                           "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rec = load_dataset(out).recordings[0]
    torch.testing.assert_close(rec.yaw.time_s, looped.recording.yaw.time_s, atol=1e-5, rtol=0)
    torch.testing.assert_close(rec.yaw.yaw_deg, looped.recording.yaw.yaw_deg, atol=1e-4, rtol=0)
    bad = subprocess.run([sys.executable, "-m", "torchdoa", "simulate", "--example", "--follow-turns",
                          str(config), "--reaction", "-1", "-o", str(tmp_path / "bad")],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "--reaction" in bad.stderr
