"""The talker tracker: synthetic measurement streams with known truth, front-back from a
head turn, the metrics against hand counts, and the TorchScript module offline, streamed
and loaded in a process that never imports torchdoa."""
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from torchdoa.functional.metrics import track_metrics
from torchdoa.functional.tracking import run_tracker

DT = 0.1


def frontal(rel_deg: torch.Tensor) -> torch.Tensor:
    """What a two-microphone ITD reports for a head-frame azimuth: the frontal one, rad."""
    a = torch.remainder(torch.deg2rad(rel_deg.double()) + math.pi, 2 * math.pi) - math.pi
    return torch.where(a.abs() > math.pi / 2, torch.sign(a) * math.pi - a, a)


def stream(truth_deg, yaw_deg=None, noise_deg=3.0, valid=None, weight=0.8, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = truth_deg.numel()
    t = torch.arange(n, dtype=torch.float64) * DT
    yaw = torch.zeros(n, dtype=torch.float64) if yaw_deg is None else yaw_deg.double()
    meas = frontal(truth_deg - yaw + noise_deg * torch.randn(n, generator=g, dtype=torch.float64))
    ok = torch.ones(n, dtype=torch.bool) if valid is None else valid
    return run_tracker(t, meas, torch.full((n,), weight, dtype=torch.float64), ok, torch.deg2rad(yaw)), t


def err_deg(a, b):
    return (a - b + 180) % 360 - 180


def noisy_frames(truth_deg, seed, noise_deg=2.0):
    """Frames every ``DT`` of a head that does not turn: times, frontal measurements of
    ``truth_deg`` with ``noise_deg`` of noise, weight 0.8, and the zero yaw."""
    n = truth_deg.numel()
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float64) * DT
    meas = frontal(truth_deg + noise_deg * torch.randn(n, generator=g, dtype=torch.float64))
    return t, meas, torch.full((n,), 0.8, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)


def save_frames(track, path):
    """A pipeline track's tracker inputs, for a process that never imports torchdoa."""
    from torchdoa.core.tracking import measurement_weight

    torch.save({"t": track.times.double(), "az": track.azimuth.double(), "good": track.good.bool(),
                "w": measurement_weight(track.confidence)}, path)


def run_without_torchdoa(code: str) -> None:
    """Run ``code`` in a fresh Python that must never import torchdoa."""
    code += '\nimport sys\nassert "torchdoa" not in sys.modules\n'
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr


def test_constant_velocity_talker_is_followed_with_bounded_error():
    truth = -40.0 + 8.0 * torch.arange(100, dtype=torch.float64) * DT  # -40 .. +39 deg
    out, _ = stream(truth)
    born = int(out[:, 4].argmax())
    assert born <= 3 and bool((out[born:, 4] == 1).all())
    assert err_deg(out[born:, 0], truth[born:]).abs().max() < 6.0
    assert out[born:, 2].unique().tolist() == [1.0]


def test_a_pause_shorter_than_the_hold_keeps_the_id_and_a_longer_one_does_not():
    truth = torch.full((150,), 30.0, dtype=torch.float64)
    valid = torch.ones(150, dtype=torch.bool)
    valid[30:60] = False  # 3 s without a measurement: shorter than the 5 s hold
    out, _ = stream(truth, valid=valid)
    assert bool((out[3:, 4] == 1).all()) and out[3:, 2].unique().tolist() == [1.0]
    valid[30:110] = False  # 8 s: the track dies 5 s after its last measurement
    out, t = stream(truth, valid=valid)
    last = float(t[29])
    assert bool((out[(t > last + 5.05) & (t < 11.0), 4] == 0).all())
    assert out[-1, 4] == 1 and out[-1, 2] == 2


def test_unconfident_or_unselected_measurements_start_no_track():
    # a fan behind the head: always the same head-frame direction, never a good frame
    # (the selector rejects it) or, when one slips through, with little confidence
    noise = torch.full((60,), 180.0, dtype=torch.float64)
    out, _ = stream(noise, valid=torch.zeros(60, dtype=torch.bool))
    assert bool((out[:, 4] == 0).all())
    out, _ = stream(noise, weight=0.1)
    assert bool((out[:, 4] == 0).all())


@pytest.mark.parametrize("world, front", [(150.0, False), (30.0, True), (-160.0, False), (-20.0, True)])
def test_a_30_degree_head_turn_resolves_front_and_back(world, front):
    n = 80
    t = torch.arange(n, dtype=torch.float64) * DT
    yaw = torch.clamp(30.0 * (t - 3.0), 0.0, 30.0) * (1 if world > 0 else -1)  # toward the talker
    out, _ = stream(torch.full((n,), world, dtype=torch.float64), yaw_deg=yaw, noise_deg=2.0)
    before, after = out[25, 3], out[-1, 3]
    assert before == pytest.approx(0.5, abs=1e-6)  # no turn yet: nothing to tell them apart
    # ... so the tracker asks for a turn toward the talker's side, and stops asking after it
    assert out[25, 5] == pytest.approx(20.0 if world > 0 else -20.0) and out[-1, 5] == 0
    if front:
        assert after > 0.95
    else:
        assert after < 0.05
    assert abs(err_deg(out[-1, 0], world - yaw[-1])) < 5.0  # the head-frame azimuth, full circle


def test_a_talker_walking_behind_the_head_after_a_turn_keeps_its_side_with_constant_velocity():
    """A turn tells the talker is in front (60 deg); then the talker walks at 15 deg/s
    across the interaural axis to behind the head. The frontal measurements go up to 80
    deg (the largest lag) and back down, as they would if the talker had turned round:
    only the motion model tells the two apart, so the constant-velocity model follows
    the talker behind and the random walk does not."""
    dt = 0.17
    n = int(16 / dt)
    t = torch.arange(n, dtype=torch.float64) * dt
    yaw = torch.clamp((t - 1.0) * 30.0, 0.0, 30.0)
    world = torch.where(t < 4.0, torch.full_like(t, 60.0), 60.0 + 15.0 * (t - 4.0))
    g = torch.Generator().manual_seed(0)
    meas = frontal(world - yaw + 3.0 * torch.randn(n, generator=g, dtype=torch.float64))
    meas = meas.clamp(-math.radians(80), math.radians(80))
    args = (t, meas, torch.full((n,), 0.8, dtype=torch.float64), torch.ones(n, dtype=torch.bool),
            torch.deg2rad(yaw))
    walking = run_tracker(*args, speeds=9, max_speed_deg_s=30.0, speed_tc_s=5.0, walk_deg_s=3.0)
    random_walk = run_tracker(*args)
    after = t > 4.0 + 60.0 / 15.0 + 1.5  # the talker crossed 90 deg (head frame) at 8 s
    rel = world - yaw
    assert walking[int(3.9 / dt), 3] > 0.95  # the turn said front
    assert (err_deg(walking[after, 0], rel[after]).abs() < 20).all()
    assert walking[-1, 3] < 0.05
    assert (err_deg(random_walk[after, 0], rel[after]).abs() > 20).all()


def test_track_metrics_against_hand_counts():
    # 10 frames: speech in 2..6 (truth 30 deg) and 8..9 (truth -150 deg), track as given
    times = torch.arange(10, dtype=torch.float64)
    speech = torch.tensor([0, 0, 1, 1, 1, 1, 1, 0, 1, 1], dtype=torch.bool)
    truth = torch.deg2rad(torch.tensor([0, 0, 30, 30, 30, 30, 30, 0, -150, -150], dtype=torch.float64))
    row = torch.tensor([-1, -1, 0, 0, 0, 0, 0, 0, 1, 1])
    track = torch.tensor([50, 0, 0, 28, 33, 45, 31, 31, -30, -148], dtype=torch.float64)
    active = torch.tensor([1, 0, 0, 1, 1, 1, 1, 1, 1, 1], dtype=torch.bool)
    m = track_metrics(times, track, active, speech, truth, row, torch.tensor([2.0, 8.0]),
                      torch.deg2rad(torch.tensor([30.0, -150.0])))
    errs = [2, 3, 15, 1, 120, 2]  # active speech frames 3, 4, 5, 6, 8, 9
    assert m["rmse_deg"] == pytest.approx(math.sqrt(sum(e * e for e in errs) / 6))
    assert m["coverage"] == pytest.approx(4 / 7)  # within 10 deg: frames 3, 4, 6, 9
    # non-speech frames 0, 1, 7: frame 0 active before any row (false), 7 held at 31 (not)
    assert m["false_track_frac"] == pytest.approx(1 / 3)
    assert m["onset_to_track_s"] == pytest.approx((1.0 + 1.0) / 2)  # rows reached at 3 and 9
    # frame 8: truth -150, track -30 is its mirror: 1 of the 7 speech frames
    assert m["front_back_confusion"] == pytest.approx(1 / 7)
    # the 3 speech frames not covered: 2 and 8 come before their rows' first hits (3, 9),
    # 5 is after it with a track 15 deg off
    assert m["uncovered_onset"] == pytest.approx(2 / 7)
    assert (m["uncovered_inactive"], m["uncovered_off_target"]) == (0.0, pytest.approx(1 / 7))
    # frame 5 without a track is inactive instead; a row never reached is all onset
    active[5] = False
    m = track_metrics(times, track, active, speech, truth, row, torch.tensor([2.0, 8.0]),
                      torch.deg2rad(torch.tensor([30.0, -150.0])))
    assert (m["uncovered_inactive"], m["uncovered_off_target"]) == (pytest.approx(1 / 7), 0.0)
    track[9] = 0.0
    m = track_metrics(times, track, active, speech, truth, row, torch.tensor([2.0, 8.0]),
                      torch.deg2rad(torch.tensor([30.0, -150.0])))
    assert m["uncovered_onset"] == pytest.approx(3 / 7)
    assert m["coverage"] + m["uncovered_onset"] + m["uncovered_inactive"] == pytest.approx(1.0)
    assert math.isnan(m["uncovered_before_measurement"])
    # the measurements: selected frames 3 (32 deg, on target), 5 (10 deg, off), 8 (-30,
    # the frontal image of -150: on target), 9 (not selected): row 0's first is frame 3,
    # row 1's frame 8, so only frame 2 comes before them
    good = torch.tensor([0, 0, 0, 1, 0, 1, 0, 0, 1, 0], dtype=torch.bool)
    az = torch.deg2rad(torch.tensor([0, 0, 30, 32, 30, 10, 30, 0, -30, -40], dtype=torch.float64))
    m = track_metrics(times, track, active, speech, truth, row, torch.tensor([2.0, 8.0]),
                      torch.deg2rad(torch.tensor([30.0, -150.0])), measured=good, measured_azimuth=az)
    assert m["uncovered_before_measurement"] == pytest.approx(1 / 7)
    good[3] = False  # row 0 then first meets the talker nowhere: its 5 speech frames
    m = track_metrics(times, track, active, speech, truth, row, torch.tensor([2.0, 8.0]),
                      torch.deg2rad(torch.tensor([30.0, -150.0])), measured=good, measured_azimuth=az)
    assert m["uncovered_before_measurement"] == pytest.approx(5 / 7)
    # the false directions fed to the tracker: of the non-speech frames 0, 1, 7 none is
    # selected; frame 7 selected at 25 deg lies 5 deg from where the talker last was
    # (30), at 0 deg 30 off (false), and frame 0 before any row is false when selected
    assert m["false_measured_frac"] == 0.0
    good[7], az[7] = True, math.radians(25.0)

    def fed():
        return track_metrics(times, track, active, speech, truth, row, torch.tensor([2.0, 8.0]),
                             torch.deg2rad(torch.tensor([30.0, -150.0])), measured=good,
                             measured_azimuth=az)["false_measured_frac"]

    assert fed() == 0.0
    az[7] = 0.0
    assert fed() == pytest.approx(1 / 3)
    good[0] = True
    assert fed() == pytest.approx(2 / 3)
    # a talker last behind the head (-150) is compared by its frontal image (-30)
    row[7], az[7] = 1, math.radians(-35.0)
    assert fed() == pytest.approx(1 / 3)


def test_first_turn_end_and_the_talkers_place_since_by_hand():
    from torchdoa.functional.metrics import first_turn_s, same_place_since

    t = torch.tensor([0.0, 5.0, 5.5, 6.0, 9.0, 9.4])
    # a 15 deg step, then on to 35 without standing still: the turn of 30 ends at 6 s
    assert first_turn_s(t, torch.tensor([0.0, 0.0, 15.0, 35.0, 35.0, 20.0]))[1] == 6.0
    # a 20 deg turn that stops, then another of 15: neither reaches 30
    assert math.isnan(first_turn_s(t, torch.tensor([0.0, 0.0, 20.0, 20.0, 20.0, 35.0]))[1])
    assert first_turn_s(t, torch.tensor([0.0, 0.0, 20.0, 20.0, 20.0, 35.0]), min_deg=15.0)[1] == 5.5
    # rows in the world: 100 (through the turn), 100 again, walking 100 -> 130, on from
    # 125 (within 20 deg), then a new place at -40
    start = torch.tensor([1.0, 7.0, 10.0, 14.0, 18.0])
    ws = torch.tensor([100.0, 100.0, 100.0, 125.0, -40.0])
    we = torch.tensor([100.0, 100.0, 130.0, 128.0, -40.0])
    frames = torch.arange(0.0, 21.0, 0.5)
    got = same_place_since(frames, start, ws, we, 6.0)
    assert torch.equal(got, (frames >= 6.0) & (frames < 18.0))
    # a jump across the +-180 seam is measured the short way: 170 -> -175 is 15 deg
    ws2, we2 = torch.tensor([170.0, -175.0]), torch.tensor([170.0, -175.0])
    got = same_place_since(frames, start[:2], ws2, we2, 6.0)
    assert torch.equal(got, frames >= 6.0)
    assert not same_place_since(frames, start, ws, we, math.nan).any()


def test_first_turn_start_and_the_turns_separation_against_a_world_model():
    """:func:`first_turn_s` gives the knot where the head last stood still and the turn's
    end; :func:`turn_separation_deg` equals the readings of a talker fixed in the world and
    of the other world direction with the same reading before the turn, each read after
    it by the frontal-only model ``asin(sin(relative azimuth))`` (numpy, by search)."""
    import numpy as np

    from torchdoa.functional.metrics import first_turn_s, turn_separation_deg

    t = torch.tensor([0.0, 5.0, 5.5, 6.0, 9.0, 9.4])
    assert first_turn_s(t, torch.tensor([0.0, 0.0, 15.0, 35.0, 35.0, 20.0])) == (5.0, 6.0)
    assert all(math.isnan(x) for x in first_turn_s(t, torch.tensor([0.0, 0.0, 20.0, 20.0, 20.0, 35.0])))

    def reading(rel_deg):
        return np.degrees(np.arcsin(np.sin(np.radians(rel_deg))))

    grid = np.arange(-180.0, 180.0, 0.01)
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(40):
        world, y0 = rng.uniform(-180, 180), rng.uniform(-60, 60)
        turn = rng.choice([-1, 1]) * rng.uniform(20, 50)
        before = reading(world - y0)
        # the other world direction whose reading before the turn is the same
        same = grid[np.abs(reading(grid - y0) - before) < 0.01]
        other = same[np.abs(((same - world + 180) % 360) - 180) > 1.0]
        if other.size == 0:  # the talker on the axis: its mirror is itself
            continue
        checked += 1
        mirror = other[np.argmin(np.abs(reading(other - y0) - before))]
        after = world - (y0 + turn)
        want = abs(reading(after) - reading(mirror - (y0 + turn)))
        got = float(turn_separation_deg(torch.tensor(((after + 180) % 360) - 180), torch.tensor(turn)))
        assert got == pytest.approx(want, abs=0.05)
    assert checked >= 35
    # a talker the turn faces: twice the turn; one it leaves near the axis: next to nothing
    assert float(turn_separation_deg(torch.tensor(0.0), torch.tensor(30.0))) == pytest.approx(60.0)
    assert float(turn_separation_deg(torch.tensor(-50.0), torch.tensor(-37.6))) < 6.0


def test_the_talkers_place_at_a_time_from_hand_made_rows():
    """:func:`talker_azimuth_at`: inside a row its interpolated azimuth; between rows where
    the last one ended, a place in the world seen from the head's yaw now; before the first
    row where it starts."""
    from torchdoa.functional.metrics import talker_azimuth_at

    rows = torch.tensor([[2.0, 4.0, 10.0, 30.0], [6.0, 8.0, 170.0, -170.0]], dtype=torch.float64)
    yaw_start, yaw_end = torch.tensor([0.0, 20.0]), torch.tensor([0.0, 20.0])

    def at(t, yaw):
        return talker_azimuth_at(t, rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], yaw_start, yaw_end, yaw)

    assert at(3.0, 0.0) == pytest.approx(20.0)
    # after the first row (world 30) the head has turned 20 left: 10 relative to it
    assert at(5.0, 20.0) == pytest.approx(10.0)
    # before any row: the first row's start, 10 in the world, seen from yaw -5
    assert at(1.0, -5.0) == pytest.approx(15.0)
    # after the last: its end (-170 at yaw 20, world -150), from yaw 40: -190, i.e. 170
    assert at(9.0, 40.0) == pytest.approx(170.0)
    assert math.isnan(talker_azimuth_at(1.0, *(torch.zeros(0),) * 6, 0.0))


def test_front_back_unasked_counts_the_confusions_without_a_turn_request():
    """``front_back_unasked``: of the resolved speech frames, the confused ones whose
    track asked for no head turn, by hand."""
    times = torch.arange(8, dtype=torch.float64)
    speech = torch.ones(8, dtype=torch.bool)
    truth = torch.deg2rad(torch.full((8,), 150.0, dtype=torch.float64))
    row = torch.zeros(8, dtype=torch.long)
    # confused (at the mirror, 30) in frames 1, 2, 3, 6; turns asked in 2 and 5
    track = torch.tensor([150, 30, 30, 30, 150, 150, 30, 150], dtype=torch.float64)
    active = torch.ones(8, dtype=torch.bool)
    asked = torch.tensor([0, 0, 1, 0, 0, 1, 0, 0], dtype=torch.bool)
    args = (times, track, active, speech, truth, row, torch.tensor([0.0]),
            torch.deg2rad(torch.tensor([150.0])))
    resolved = times >= 1
    m = track_metrics(*args, after_turn=resolved, resolved=resolved, asked=asked)
    assert m["front_back_resolved"] == pytest.approx(4 / 7)
    assert m["front_back_unasked"] == pytest.approx(3 / 7)
    assert math.isnan(track_metrics(*args, after_turn=resolved, resolved=resolved)["front_back_unasked"])
    assert math.isnan(track_metrics(*args, asked=asked)["front_back_unasked"])


def test_front_back_after_the_turn_against_hand_counts():
    times = torch.arange(10, dtype=torch.float64)
    speech = torch.tensor([1, 1, 1, 1, 0, 1, 1, 1, 1, 1], dtype=torch.bool)
    truth = torch.deg2rad(torch.tensor([150, 150, 150, 150, 0, 150, 150, 150, 90, 150], dtype=torch.float64))
    row = torch.tensor([0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    # confused (at the mirror, 30) in frames 0, 1, 5; frame 8 is in the band; 9 inactive
    track = torch.tensor([30, 30, 148, 152, 150, 30, 151, 149, 90, 150], dtype=torch.float64)
    active = torch.tensor([1, 1, 1, 1, 1, 1, 1, 1, 1, 0], dtype=torch.bool)
    after = times >= 3
    args = (times, track, active, speech, truth, row, torch.tensor([0.0, 5.0]),
            torch.deg2rad(torch.tensor([150.0, 150.0])))
    m = track_metrics(*args, after_turn=after)
    # counted after the turn: speech frames 3, 5, 6, 7, 9 (8 in the band); confused: 5
    assert m["front_back_after_turn"] == pytest.approx(1 / 5)
    assert m["front_back_confusion"] == pytest.approx(3 / 8)
    assert math.isnan(track_metrics(*args)["front_back_after_turn"])
    assert math.isnan(track_metrics(*args, after_turn=times > 100)["front_back_after_turn"])


def test_still_axis_crossing_by_hand():
    """When the talker first crosses the interaural axis with the head still, from rows
    whose crossing times are worked out by hand."""
    from torchdoa.functional.metrics import still_axis_crossing_s

    def crossing(rows, since=0.0):
        r = torch.tensor(rows, dtype=torch.float64)
        return still_axis_crossing_s(r[:, 0], r[:, 1], r[:, 2], r[:, 3], r[:, 4], r[:, 5], since)

    # 60 -> 120 over 2-8 s crosses +90 half way, at 5 s
    assert crossing([[2, 8, 60, 120, 10, 10]]) == pytest.approx(5.0)
    # -80 -> -100 over 0-4 s crosses -90 at 2 s; 170 -> -170 crosses the back (180), not the axis
    assert crossing([[0, 4, 170, -170, 0, 0], [5, 9, -80, -100, 0, 0]]) == pytest.approx(7.0)
    assert crossing([[0, 4, 170, -170, 0, 0]]) == math.inf
    # the short way round: 100 -> -100 passes 180, not 0, so it never crosses
    assert crossing([[0, 4, 100, -100, 0, 0]]) == math.inf
    # a crossing while the head turns (yaw 0 -> 30) tells the side again: not counted
    assert crossing([[0, 2, 80, 110, 0, 30], [3, 7, 110, 70, 30, 30]]) == pytest.approx(3 + 4 * 20 / 40)
    # crossings before since_s are not counted; the first after it is
    assert crossing([[0, 2, 80, 100, 0, 0], [3, 5, 100, 80, 0, 0]], since=2.5) == pytest.approx(4.0)


def test_front_back_resolved_stops_at_a_still_crossing():
    """``front_back_resolved`` counts the ``resolved`` frames only, and ``evaluate``'s
    reference stops them where the talker crosses the axis with the head still."""
    times = torch.arange(10, dtype=torch.float64)
    speech = torch.ones(10, dtype=torch.bool)
    truth = torch.deg2rad(torch.tensor([30, 30, 30, 30, 30, 150, 150, 150, 150, 150], dtype=torch.float64))
    row = torch.zeros(10, dtype=torch.long)
    # the track stays in front: right before the crossing, at the mirror after it
    track = torch.full((10,), 30.0, dtype=torch.float64)
    active = torch.ones(10, dtype=torch.bool)
    args = (times, track, active, speech, truth, row, torch.tensor([0.0]),
            torch.deg2rad(torch.tensor([150.0])))
    after = times >= 2
    m = track_metrics(*args, after_turn=after, resolved=after & (times < 4.5))
    assert m["front_back_after_turn"] == pytest.approx(5 / 8)
    assert m["front_back_resolved"] == 0.0
    assert math.isnan(track_metrics(*args, after_turn=after)["front_back_resolved"])


def test_evaluate_track_reports_front_back_after_the_turn(tmp_path):
    """``evaluate --track`` on a dataset with a REC.yaw.csv: the JSON's
    ``front_back_after_turn`` is the library's for the recording whose head turns and
    "nan" for the others, and the text table has the column."""
    import json
    from dataclasses import replace

    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track, score_recording_track
    from torchdoa.io.config import Params
    from torchdoa.io.dataset import Labels, YawTrack, example_path, load_dataset, write_dataset

    ds = load_dataset(example_path())
    rec = ds.recordings[0]
    turn = YawTrack(torch.tensor([0.0, 10.0, 10.8], dtype=torch.float64),
                    torch.tensor([0.0, 0.0, -40.0], dtype=torch.float64))
    lab = rec.labels  # the talker stays put in the world while the head turns right
    lab = Labels(lab.start_s, lab.end_s, lab.azimuth_start_deg - turn.at(lab.start_s),
                 lab.azimuth_end_deg - turn.at(lab.end_s))
    turned = replace(rec, yaw=turn, labels=lab)
    write_dataset(replace(ds, recordings=[turned, ds.recordings[1]]), tmp_path / "ds")
    cmd = [sys.executable, "-m", "torchdoa", "evaluate", str(tmp_path / "ds"), "--track",
           "--ear-distance", "0.18"]
    done = subprocess.run(cmd + ["--json"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    got = [r["track"]["front_back_after_turn"] for r in report["recordings"]]
    back = load_dataset(tmp_path / "ds").recordings
    params = Params(ear_distance_m=0.18)
    tr = Pipeline(params).estimate(back[0].audio)
    want = score_recording_track(recording_track(tr, back[0], params), tr.times, back[0])
    assert math.isfinite(want["front_back_after_turn"])
    assert got[0] == pytest.approx(want["front_back_after_turn"], abs=1e-9)
    assert got[1] == "nan"  # the JSON reports write non-finite numbers as strings
    resolved = report["recordings"][0]["track"]["front_back_resolved"]
    assert resolved == pytest.approx(want["front_back_resolved"], abs=1e-9)
    # the reference's resolved frames: those after the turn before any still crossing
    from torchdoa.core.tracking import track_reference
    from torchdoa.functional.metrics import first_turn_s, still_axis_crossing_s

    ref = track_reference(tr.times, back[0])
    lab, yaw = back[0].labels, back[0].yaw
    crossed = still_axis_crossing_s(lab.start_s, lab.end_s, lab.azimuth_start_deg, lab.azimuth_end_deg,
                                    yaw.at(lab.start_s), yaw.at(lab.end_s),
                                    first_turn_s(yaw.time_s, yaw.yaw_deg)[1])
    assert torch.equal(ref["resolved"], ref["after_turn"] & (tr.times.double() < crossed))
    # the turn's separation: the talker where the labels put them at the turn's end (10.8 s)
    from torchdoa.functional.metrics import talker_azimuth_at, turn_separation_deg

    talker = talker_azimuth_at(10.8, lab.start_s, lab.end_s, lab.azimuth_start_deg, lab.azimuth_end_deg,
                               yaw.at(lab.start_s), yaw.at(lab.end_s), -40.0)
    sep = report["recordings"][0]["track"]["turn_separation_deg"]
    assert sep == pytest.approx(float(turn_separation_deg(torch.tensor(talker), torch.tensor(-40.0))))
    assert report["recordings"][1]["track"]["turn_separation_deg"] == "nan"
    unasked = report["recordings"][0]["track"]["front_back_unasked"]
    assert unasked == pytest.approx(want["front_back_unasked"], abs=1e-9)
    assert unasked <= resolved + 1e-12
    text = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert text.returncode == 0 and "after_turn" in text.stdout and "turn_sep" in text.stdout


def test_scripted_tracker_streams_the_offline_columns_and_loads_without_torchdoa(tmp_path):
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import TalkerTracker, recording_track
    from torchdoa.io.config import Params
    from torchdoa.io.dataset import example_path, load_dataset

    rec = load_dataset(example_path()).recordings[0]
    params = Params(ear_distance_m=0.18)
    track = Pipeline(params).estimate(rec.audio)
    offline = recording_track(track, rec, params)
    assert offline[:, 4].sum() > 0
    path = tmp_path / "tracker.ts"
    torch.jit.save(torch.jit.script(TalkerTracker(params)), str(path))
    save_frames(track, tmp_path / "frames.pt")
    code = f"""
import sys, torch
m = torch.jit.load({str(path)!r})
d = torch.load({str(tmp_path / 'frames.pt')!r})
state = m.initial_state()
yaw = torch.zeros((), dtype=torch.float64)
rows = []
for i in range(d["t"].numel()):
    out, state = m(d["t"][i], d["az"][i], d["w"][i], d["good"][i], yaw, state)
    rows.append(out)
torch.save(torch.stack(rows), {str(tmp_path / 'streamed.pt')!r})
"""
    run_without_torchdoa(code)
    streamed = torch.load(tmp_path / "streamed.pt")
    assert torch.allclose(streamed, offline, equal_nan=True)


@pytest.mark.parametrize("config,stages,support", [(None, None, 0.0), ("robot_track_silero.toml", None, 0.0),
                                                  ("robot_track_silero.toml", None, 4.0), (None, 3, 0.0)])
def test_exported_tracking_stream_gives_the_offline_rows_and_track(tmp_path, config, stages, support):
    """``torchdoa export --track`` (the defaults, the robot configuration with the
    confidence and silero-vad gates and its three stages, with and without the hold of
    the rejected frames silero calls speech, ``--track-support``, and the defaults spread
    over three chunks, ``--stream-stages 3``): loaded in a process that never imports
    torchdoa and fed 10 ms chunks, then flushed, its rows are the offline estimate's and
    its track rows the offline tracker's."""
    from pathlib import Path

    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track
    from torchdoa.io.config import Params, load_params
    from torchdoa.io.dataset import example_path, load_dataset

    rec = load_dataset(example_path()).recordings[1]
    path = tmp_path / "doa_track.ts"
    extra_args = [] if stages is None else ["--stream-stages", str(stages)]
    params = Params()
    if config is not None:
        file = Path(__file__).resolve().parents[1] / "configs" / config
        extra_args += ["--config", str(file)]
        params = load_params(file)
    params = params.replace(stream_stages=stages or params.stream_stages)
    if support:
        # a loose gate and every track young, so that silero's say changes the track of
        # this short recording
        extra_args += ["--track-support", str(support), "--track-gate", "0.3", "--track-confirm", "30",
                       "--track-young-hold", "0.5", "--track-min-weight", "0"]
        params = params.replace(track_support_s=support, track_gate=0.3, track_confirm_s=30.0,
                                track_young_hold_s=0.5, track_min_weight=0.0)
    done = subprocess.run([sys.executable, "-m", "torchdoa", "export", "--track", "-o", str(path),
                           *extra_args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    torch.save(rec.audio.float(), tmp_path / "audio.pt")
    code = f"""
import json, sys, torch
extra = {{"torchdoa.json": ""}}
m = torch.jit.load({str(path)!r}, _extra_files=extra)
meta = json.loads(extra["torchdoa.json"])
audio = torch.load({str(tmp_path / 'audio.pt')!r})
rows, tracks = [], []
yaw = torch.zeros((), dtype=torch.float64)
for i in range(0, audio.shape[1], 160):
    r, t = m(audio[:, i:i + 160].contiguous(), yaw)
    rows.append(r)
    tracks.append(t)
assert meta["stream_stages"] == {params.stream_stages}
r, t = m.flush()  # the last frames' rows and track rows, waiting for their later stages
rows.append(r)
tracks.append(t)
torch.save((torch.cat(rows), torch.cat(tracks), meta["track_columns"]), {str(tmp_path / 'out.pt')!r})
"""
    run_without_torchdoa(code)
    rows, tracks, columns = torch.load(tmp_path / "out.pt")
    assert columns[:5] == ["track_azimuth_deg", "track_std_deg", "track_id", "p_front", "active"]
    track = Pipeline(params).estimate(rec.audio)
    assert rows.shape[0] == len(track)
    assert torch.allclose(rows[:, 2].double(), track.azimuth.double(), atol=1e-5)
    assert torch.equal(rows[:, 4].bool(), track.good)
    offline = recording_track(track, rec, params)
    assert offline[:, 4].sum() > 0
    assert torch.allclose(tracks, offline, atol=1e-4, equal_nan=True)
    if support:
        # silero's say reached the tracker: it calls some frames speech and some not, and
        # the hold it gates is not the ungated one
        assert track.speech is not None and track.speech.any() and not track.speech.all()
        from dataclasses import replace

        ungated = recording_track(replace(track, speech=None), rec, params)
        assert not torch.allclose(ungated, offline, equal_nan=True)


def test_three_stages_give_the_same_rows_and_track_two_chunks_later():
    """``stream_stages = 3`` (the frame's timing, its selection and the tracker in three
    consecutive chunks) with the head turning every chunk: the rows and the track rows
    are the one-stage module's to the bit, each two calls later, and the tracker reads the
    yaw of the chunk that completed the frame; scripted too. Two stages give them one
    call later. The side filter is on, so its state too is carried between the chunks."""
    from torchdoa.core.streaming import script
    from torchdoa.core.tracking import TrackingDOA
    from torchdoa.io.config import Params
    from torchdoa.io.dataset import example_path, load_dataset

    rec = load_dataset(example_path()).recordings[1]
    audio = rec.audio.float()
    params = Params(ear_distance_m=0.18, track_side_walk_deg_s=3.0)

    def run(module):
        rows, tracks, calls = [], [], []
        for j, i in enumerate(range(0, audio.size(1), 160)):
            yaw = torch.tensor(0.4 * math.sin(j / 40.0), dtype=torch.float64)
            r, t = module(audio[:, i:i + 160].contiguous(), yaw)
            rows.append(r)
            tracks.append(t)
            calls += [j] * r.size(0)
        r, t = module.flush()
        return torch.cat(rows + [r]), torch.cat(tracks + [t]), calls + [-1] * r.size(0)

    rows, tracks, calls = run(TrackingDOA(params, rec.sample_rate))
    assert tracks[:, 4].sum() > 10 and calls[-1] >= 0
    # the yaw matters: the track in the head frame moves with it
    still = TrackingDOA(params, rec.sample_rate)
    still_tracks = torch.cat([still(audio[:, i:i + 160].contiguous(), torch.zeros((), dtype=torch.float64))[1]
                              for i in range(0, audio.size(1), 160)])
    assert not torch.allclose(still_tracks.nan_to_num(), tracks.nan_to_num())
    # the state, the side filter's with it, is carried between the calls: the track rows
    # are the offline tracker's over the stream's own rows, each at its chunk's yaw
    from torchdoa.core.tracking import track_columns

    m = TrackingDOA(params, rec.sample_rate)
    # the rows flush gives are tracked at the last call's yaw
    final = (audio.size(1) - 1) // 160
    done = torch.tensor([c if c >= 0 else final for c in calls], dtype=torch.float64)
    yaw_deg = torch.rad2deg(0.4 * torch.sin(done / 40.0))
    offline = track_columns(rows[:, m.i_time].double(), rows[:, m.i_azimuth].double(), rows[:, m.i_good] > 0,
                            rows[:, m.i_confidence].double(), params, yaw_deg)
    assert torch.allclose(offline, tracks, equal_nan=True)
    last = (audio.size(1) - 1) // 160
    for stages, module in ((2, TrackingDOA(params.replace(stream_stages=2), rec.sample_rate)),
                           (3, TrackingDOA(params.replace(stream_stages=3), rec.sample_rate)),
                           (3, script(TrackingDOA(params.replace(stream_stages=3), rec.sample_rate)))):
        r, t, c = run(module)
        assert torch.equal(r, rows)
        assert torch.equal(t.nan_to_num(-99.0), tracks.nan_to_num(-99.0))
        assert c == [k + stages - 1 if k + stages - 1 <= last else -1 for k in calls]


def test_pt2_tracker_step_loads_without_torchdoa_and_gives_the_offline_track(tmp_path):
    """``torchdoa export --track --format pt2`` (the constant-velocity model on, births
    after a pause, the side kept, young tracks, revival, support and the reflection at
    the axis, which changes nothing at yaw 0 but which the program always runs): the per-frame
    program, with its state built from ``torchdoa.json`` alone in a process that never
    imports torchdoa, reproduces the offline tracker over a recording."""
    from dataclasses import replace

    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track
    from torchdoa.io.config import Params
    from torchdoa.io.dataset import example_path, load_dataset

    rec = load_dataset(example_path()).recordings[2]
    plain = replace(Params(), track_max_speed_deg_s=30.0, track_walk_deg_s=6.0)
    params = replace(plain, track_pause_birth_s=1.0, track_keep_side=0.5, track_confirm_s=2.0,
                     track_young_hold_s=0.5, track_coast_s=0.5, track_young_yield=1.0,
                     track_revive_s=1.0, track_still_walk_deg_s=2.0, track_support_s=1.5,
                     track_axis_reflect=1.0, track_side_walk_deg_s=3.0)
    path = tmp_path / "track.pt2"
    done = subprocess.run([sys.executable, "-m", "torchdoa", "export", "--track", "--format", "pt2",
                           "--track-max-speed", "30", "--track-walk", "6", "--track-pause-birth", "1",
                           "--track-keep-side", "0.5", "--track-confirm", "2",
                           "--track-young-hold", "0.5", "--track-coast", "0.5", "--track-young-yield", "1",
                           "--track-revive", "1", "--track-still-walk", "2", "--track-support", "1.5",
                           "--track-axis-reflect", "1", "--track-side-walk", "3", "-o", str(path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    track = Pipeline(params).estimate(rec.audio)
    offline = recording_track(track, rec, params)
    assert offline[:, 4].sum() > 0
    # the two options change this recording's track, so the program is checked on them
    assert not torch.allclose(offline, recording_track(track, rec, plain), equal_nan=True)
    save_frames(track, tmp_path / "frames.pt")
    code = f"""
import json, sys, torch
extra = {{"torchdoa.json": ""}}
m = torch.export.load({str(path)!r}, extra_files=extra).module()
meta = json.loads(extra["torchdoa.json"])
state = []
for name, s in meta["state"].items():
    dtype = getattr(torch, s["dtype"])
    t = torch.zeros(s["shape"], dtype=dtype)
    if name == "belief":
        t = torch.full(s["shape"], 1.0 / t.numel(), dtype=dtype)
    elif name in ("last_s", "cand_s", "heard_s"):
        t = torch.full(s["shape"], -1e9, dtype=dtype)
    state.append(t)
d = torch.load({str(tmp_path / 'frames.pt')!r})
yaw = torch.zeros((), dtype=torch.float64)
rows = []
for i in range(d["t"].numel()):
    out, *state = m(d["t"][i], d["az"][i], d["w"][i], d["good"][i], yaw, *state)
    rows.append(out)
torch.save(torch.stack(rows), {str(tmp_path / 'streamed.pt')!r})
"""
    run_without_torchdoa(code)
    streamed = torch.load(tmp_path / "streamed.pt")
    assert torch.allclose(streamed, offline, equal_nan=True)


def test_a_track_held_in_the_world_while_the_head_turns_is_not_false():
    # talk 0..2 s at 30 deg (head frame, yaw 0); the head turns 40 deg left during the
    # pause, so the talker's place is now at -10 deg in the head frame: a track there is
    # held at the talker, one still at 30 deg is 40 deg away from it
    times = torch.arange(6, dtype=torch.float64)
    speech = torch.tensor([1, 1, 0, 0, 0, 0], dtype=torch.bool)
    truth = torch.deg2rad(torch.tensor([30, 30, 0, 0, 0, 0], dtype=torch.float64))
    row = torch.zeros(6, dtype=torch.long)
    yaw = torch.deg2rad(torch.tensor([0, 0, 0, 40, 40, 40], dtype=torch.float64))
    track = torch.tensor([30, 30, 30, -10, -10, 30], dtype=torch.float64)
    active = torch.ones(6, dtype=torch.bool)
    args = (times, track, active, speech, truth, row, torch.tensor([0.0]),
            torch.deg2rad(torch.tensor([30.0])))
    turned = track_metrics(*args, yaw=yaw, row_end_yaw=torch.zeros(1, dtype=torch.float64))
    assert turned["false_track_frac"] == pytest.approx(1 / 4)  # only frame 5 (30 deg, 40 away)
    still = track_metrics(*args)  # without the yaw: frames 3 and 4 look away from 30 deg
    assert still["false_track_frac"] == pytest.approx(2 / 4)


def test_ego_noise_map_keeps_the_robots_own_noise_from_starting_a_track():
    # 20 s of a fan straight ahead (head frame 0 deg): rejected frames with a confident
    # peak, one in four slipping through the selector; then a talker at 40 deg
    n_noise, n_talk = 200, 60
    truth = torch.cat([torch.zeros(n_noise), torch.full((n_talk,), 40.0)]).double()
    valid = torch.cat([torch.arange(n_noise) % 4 == 0, torch.ones(n_talk, dtype=torch.bool)])
    off, _ = stream(truth, valid=valid, noise_deg=1.0)
    on_opts = dict(ego_suppress=1.0, ego_tc_s=30.0)
    g = torch.Generator().manual_seed(0)
    t = torch.arange(truth.numel(), dtype=torch.float64) * DT
    meas = frontal(truth + 1.0 * torch.randn(truth.numel(), generator=g, dtype=torch.float64))
    zero = torch.zeros_like(t)
    on = run_tracker(t, meas, torch.full_like(t, 0.8), valid, zero, **on_opts)
    assert off[:n_noise, 4].sum() > 100  # without the map the fan is tracked
    assert on[20:n_noise, 4].sum() == 0  # with it, once the map has seen the fan, never
    assert bool((on[n_noise + 5:, 4] == 1).all())
    assert err_deg(on[n_noise + 5:, 0], truth[n_noise + 5:]).abs().max() < 5.0


@pytest.mark.parametrize("memory", [0.0, 0.5])
def test_memory_keeps_the_side_a_turn_told_apart_for_the_talkers_next_track(memory):
    # a talker behind (150 deg world); the head turns 30 deg toward them at 3-4 s; they
    # fall silent for 8 s (longer than the 5 s hold: the track dies) and speak again
    # from the same place: the new track starts with nothing but its prior to tell front
    # from back
    n = 200
    t = torch.arange(n, dtype=torch.float64) * DT
    yaw = torch.clamp(30.0 * (t - 3.0), 0.0, 30.0)
    valid = torch.ones(n, dtype=torch.bool)
    valid[60:140] = False
    g = torch.Generator().manual_seed(0)
    meas = frontal(150.0 - yaw + 2.0 * torch.randn(n, generator=g, dtype=torch.float64))
    out = run_tracker(t, meas, torch.full((n,), 0.8, dtype=torch.float64), valid, torch.deg2rad(yaw),
                      memory=memory)
    assert out[59, 3] < 0.05  # the turn resolved it: behind
    assert out[130, 4] == 0 and out[-1, 4] == 1 and out[-1, 2] == 2  # died, and a new track
    if memory > 0:
        assert out[-1, 3] < 0.4  # the back holds more: the track is reported behind
        assert abs(err_deg(out[-1, 0], 150.0 - 30.0)) < 5.0
    else:
        assert out[-1, 3] == pytest.approx(0.5, abs=0.05)  # nothing tells them apart


def scripted_rows(params, t, meas, w, valid, yaw):
    """The scripted single-stream tracker of ``params`` stepped frame by frame over a
    stream: its ``(frames, 6)`` output rows."""
    from torchdoa.core.tracking import TalkerTracker

    m = torch.jit.script(TalkerTracker(params))
    state = m.initial_state()
    rows = []
    for i in range(t.numel()):
        o, state = m(t[i], meas[i], w[i], valid[i], yaw[i], state)
        rows.append(o)
    return torch.stack(rows)


def scripted_rows_and_bound(params, stream, want, option):
    """The scripted single-stream tracker of ``params`` gives ``want`` over ``stream``
    (times, measurements, weights, valid flags, yaw), and ``Params`` refuses a negative
    ``option``, naming it: the tail of every option's test."""
    from dataclasses import replace

    from torchdoa.io.config import Params

    assert torch.allclose(scripted_rows(params, *stream), want, equal_nan=True)
    with pytest.raises(ValueError, match=option):
        replace(Params(), **{option: -1.0})


def pause_stream():
    """A talker at 30 deg (0-1.9 s) with one stray frame at -60 deg mid-turn (1.0 s) and
    one at 80 deg at the turn's end (1.9 s); 2 s without a measurement; then the talker
    speaks from -40 deg (4.0-5.9 s). Frames every 0.1 s, weight 0.8."""
    truth = torch.cat([torch.full((40,), 30.0), torch.full((20,), -40.0)]).double()
    truth[10], truth[19] = -60.0, 80.0
    valid = torch.ones(60, dtype=torch.bool)
    valid[20:40] = False
    t, meas, w, yaw = noisy_frames(truth, seed=3, noise_deg=1.0)
    return t, meas, w, valid, yaw


def test_pause_birth_starts_a_new_turns_track_at_its_first_frame():
    t, meas, w, valid, yaw = pause_stream()
    off = run_tracker(t, meas, w, valid, yaw)
    on = run_tracker(t, meas, w, valid, yaw, pause_birth_s=1.0)
    # without it, the track holds 30 deg until three frames at -40 agree
    assert off[40, 2] == 1 and abs(err_deg(off[40, 0], 30.0)) < 5.0 and off[42, 2] == 2
    # with it, the first frame after the 2 s pause is the new track, its likelihood alone
    # (the stray candidate at 80 deg before the pause is not multiplied in)
    assert on[40, 2] == 2 and on[40, 4] == 1 and abs(err_deg(on[40, 0], -40.0)) < 3.0
    assert on[40:, 2].unique().tolist() == [2.0]
    # a stray frame inside a turn (0.1 s after the last measurement) is no pause: no birth
    assert on[:40, 2].unique().tolist() == off[2:40, 2].unique().tolist() == [1.0]
    assert err_deg(on[10:40, 0], 30.0).abs().max() < 3.0
    # the first frame of all births alone too (nothing came before it)
    assert on[0, 4] == 1 and off[0, 4] == 0
    # the pause is measured from the last candidate as well as the last accepted frame:
    # a threshold longer than the 2.1 s since the stray frame at 1.9 s waits for three
    late = run_tracker(t, meas, w, valid, yaw, pause_birth_s=2.15)
    assert late[40, 2] == 1 and late[42, 2] == 2


def test_scripted_tracker_with_pause_birth_equals_the_offline_run():
    from dataclasses import replace

    from torchdoa.io.config import Params

    t, meas, w, valid, yaw = pause_stream()
    rows = scripted_rows(replace(Params(), track_pause_birth_s=1.0), t, meas, w, valid, yaw)
    assert torch.allclose(rows, run_tracker(t, meas, w, valid, yaw, pause_birth_s=1.0), equal_nan=True)
    with pytest.raises(ValueError, match="track_pause_birth_s"):
        replace(Params(), track_pause_birth_s=-1.0)


@pytest.mark.parametrize("keep_side", [0.0, 0.9])
def test_keep_side_carries_a_turns_front_back_to_a_talker_who_moved(keep_side):
    # a talker behind at 150 deg (world); the head turns 30 deg toward them at 3-4 s; 2 s
    # of silence (the track is held); then they speak from -160 deg (world), a place
    # whose frontal reading (10 deg) the old track does not explain: a pause birth. The
    # new place's two hypotheses are symmetric about the head's axis, so only the side
    # kept from the old track can tell them apart (no later turn does).
    n = 160
    t = torch.arange(n, dtype=torch.float64) * DT
    yaw = torch.clamp(30.0 * (t - 3.0), 0.0, 30.0)
    world = torch.where(t < 6.0, torch.full_like(t, 150.0), torch.full_like(t, -160.0))
    valid = torch.ones(n, dtype=torch.bool)
    valid[60:80] = False
    g = torch.Generator().manual_seed(0)
    meas = frontal(world - yaw + 2.0 * torch.randn(n, generator=g, dtype=torch.float64))
    out = run_tracker(t, meas, torch.full((n,), 0.8, dtype=torch.float64), valid, torch.deg2rad(yaw),
                      pause_birth_s=1.0, keep_side=keep_side)
    assert out[59, 3] < 0.05 and out[59, 2] == 1  # the turn resolved it: behind
    assert out[80, 2] == 2 and (out[80:, 2] == 2).all()  # born at the first frame after the pause
    if keep_side > 0:
        # prior odds 0.05 : 0.95 of the old belief, mixed 0.9 with 1: 0.14 : 1.86 = 0.07
        assert (out[80:, 3] < 0.1).all()
        assert err_deg(out[80:, 0], -160.0 - 30.0).abs().max() < 5.0
    else:
        assert out[80:, 3].sub(0.5).abs().max() < 0.05  # nothing tells them apart
    # the scripted module (the streaming path) gives the same rows
    from dataclasses import replace

    from torchdoa.io.config import Params

    rows = scripted_rows(replace(Params(), track_pause_birth_s=1.0, track_keep_side=keep_side), t, meas,
                         torch.full((n,), 0.8, dtype=torch.float64), valid, torch.deg2rad(yaw))
    assert torch.allclose(rows, out, equal_nan=True)


def test_a_young_track_is_held_for_the_young_hold_and_a_confirmed_one_for_the_hold():
    # a talker at 30 deg followed for 3 s (0-3 s), 3 s of silence; then a burst of four
    # frames at -50 deg (a knock that passes the selection, 0.3 s) and silence to the end
    n = 120
    t = torch.arange(n, dtype=torch.float64) * DT
    truth = torch.where(t < 3.0, torch.full_like(t, 30.0), torch.full_like(t, -50.0))
    valid = (t < 3.0) | ((t >= 6.0) & (t < 6.35))
    t, meas, w, yaw = noisy_frames(truth, seed=0)
    opts = dict(birth_count=3, hold_s=5.0)
    off = run_tracker(t, meas, w, valid, yaw, **opts)
    on = run_tracker(t, meas, w, valid, yaw, confirm_s=1.5, young_hold_s=0.45, **opts)
    last_burst = 63  # t = 6.3 s
    # the talker's track was followed for 3 s: confirmed, held through the 3 s pause in both
    assert (off[2:60, 4] == 1).all() and (on[2:60, 4] == 1).all() and (on[2:60, 2] == 1).all()
    # the burst starts a second track in both; without confirm_s it is held 5 s
    assert on[last_burst, 2] == off[last_burst, 2] == 2
    assert (off[last_burst:110, 4] == 1).all()  # to 11 s
    # young (followed 0.1 s of the 1.5 it needs) it is dropped 0.45 s after its last frame
    assert (on[last_burst:last_burst + 5, 4] == 1).all() and (on[last_burst + 5:, 4] == 0).all()
    # young_hold_s above hold_s holds for hold_s, as a confirmed track is
    long = run_tracker(t, meas, w, valid, yaw, confirm_s=1.5, young_hold_s=9.0, **opts)
    assert torch.allclose(long, off, equal_nan=True)
    # the scripted module (the streaming path) gives the same rows
    from dataclasses import replace

    from torchdoa.io.config import Params

    p = replace(Params(), track_birth_count=3, track_hold_s=5.0, track_confirm_s=1.5,
                track_young_hold_s=0.45)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw), on, "track_young_hold_s")


def test_a_young_track_yields_to_the_next_turns_first_frame():
    # a talker at 30 deg for 3 s, 3 s of silence, a knock at -50 deg (four frames,
    # 6.0-6.3 s: a young track), and 0.4 s later (less than the pause birth's 1 s) the
    # talker again, now at 60 deg, for 2 s
    n = 100
    t = torch.arange(n, dtype=torch.float64) * DT
    truth = torch.where(t < 3.0, torch.full_like(t, 30.0),
                        torch.where(t < 6.5, torch.full_like(t, -50.0), torch.full_like(t, 60.0)))
    truth[20] = -50.0  # a stray frame at 2.0 s, inside the first turn
    valid = (t < 3.0) | ((t >= 6.0) & (t < 6.35)) | ((t >= 6.7) & (t < 8.7))
    t, meas, w, yaw = noisy_frames(truth, seed=1)
    opts = dict(birth_count=3, hold_s=5.0, confirm_s=1.5, young_hold_s=2.0, pause_birth_s=1.0)
    off = run_tracker(t, meas, w, valid, yaw, **opts)
    on = run_tracker(t, meas, w, valid, yaw, young_yield=1.0, **opts)
    first = 67  # t = 6.7 s, the talker's first frame at 60 deg
    # the knock starts a track (a pause birth) in both, young at the talker's return
    assert off[63, 2] == on[63, 2] == 2 and abs(err_deg(on[63, 0], -50.0)) < 5.0
    # without the yield the knock's track holds until three frames at 60 deg agree
    assert off[first, 2] == 2 and abs(err_deg(off[first, 0], -50.0)) < 5.0
    assert off[first + 2, 2] == 3
    # with it the talker's first frame is their track, and it stays theirs
    assert on[first, 2] == 3 and abs(err_deg(on[first, 0], 60.0)) < 5.0
    assert on[first:88, 2].unique().tolist() == [3.0]
    assert err_deg(on[first:88, 0], 60.0).abs().max() < 5.0
    # a confirmed track does not yield: the stray frame at 2.0 s (the talker followed for
    # 2 s, confirmed at 1.5) starts nothing, as without the option
    assert on[:60, 2].unique().tolist() == off[:60, 2].unique().tolist() == [1.0]
    assert abs(err_deg(on[20, 0], 30.0)) < 5.0
    # the scripted module (the streaming path) gives the same rows
    from dataclasses import replace

    from torchdoa.io.config import Params

    p = replace(Params(), track_birth_count=3, track_hold_s=5.0, track_confirm_s=1.5,
                track_young_hold_s=2.0, track_pause_birth_s=1.0, track_young_yield=1.0)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw), on, "track_young_yield")


def test_a_dropped_young_track_revives_on_a_frame_it_expects():
    # a talker at -15 deg whose frames pass the selection sparsely: two frames, 1.0 s
    # without one, two more, 1.0 s, two more (0-4 s); then 3 s of silence and a knock at
    # 60 deg (two frames at 8.0 s) that never recurs
    n = 100
    t = torch.arange(n, dtype=torch.float64) * DT
    truth = torch.where(t < 7.5, torch.full_like(t, -15.0), torch.full_like(t, 60.0))
    valid = torch.zeros(n, dtype=torch.bool)
    valid[[0, 1, 12, 13, 24, 25, 80, 81]] = True
    # one stray frame elsewhere while the track is dropped, too weak to be a candidate
    truth[7], valid[7] = 60.0, True
    t, meas, w, yaw = noisy_frames(truth, seed=2)
    w[7] = 0.2
    opts = dict(birth_count=3, hold_s=5.0, confirm_s=1.5, young_hold_s=0.5, pause_birth_s=0.8)
    off = run_tracker(t, meas, w, valid, yaw, **opts)
    on = run_tracker(t, meas, w, valid, yaw, revive_s=1.5, **opts)
    # without it: three young tracks, each dropped 0.5 s after its frames
    assert off[:30, 2].unique().tolist() == [0.0, 1.0, 2.0, 3.0]
    assert off[8, 4] == 0 and off[20, 4] == 0
    # with it: one track; dropped at 0.6-1.1 s (still young), revived at 1.2 s with its id,
    # confirmed at 2.5 s (followed 2.5 s since its birth), then held through the pause
    assert on[:30, 2].max() == 1 and on[8, 4] == 0 and on[12, 4] == 1 and on[12, 2] == 1
    assert (on[24:75, 4] == 1).all() and err_deg(on[24:75, 0], -15.0).abs().max() < 5.0
    # the knock starts its own young track (far from the talker's), dropped after 0.5 s
    assert on[80, 2] == 2 and (on[87:, 4] == 0).all()
    # the stray frame at 0.7 s, which the dropped track does not expect, revives nothing
    assert on[7, 4] == 0 and on[7, 2] == 0
    # the scripted module (the streaming path) gives the same rows
    from dataclasses import replace

    from torchdoa.io.config import Params

    p = replace(Params(), track_birth_count=3, track_hold_s=5.0, track_confirm_s=1.5,
                track_young_hold_s=0.5, track_pause_birth_s=0.8, track_revive_s=1.5)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw), on, "track_revive_s")


def turn_away_from_a_talker_behind(n):
    """``n`` frames every ``DT`` of a talker standing at -149 deg (world) while the head
    turns from 0 to -42 deg at 3.0-3.6 s: the times, the yaw (deg), the frontal readings
    with 2 deg of noise, and the generator that drew them (seed 4), for a test's further
    draws."""
    t = torch.arange(n, dtype=torch.float64) * DT
    yaw_deg = torch.where(t < 3.0, torch.zeros_like(t),
                          torch.where(t < 3.6, -70.0 * (t - 3.0), torch.full_like(t, -42.0)))
    g = torch.Generator().manual_seed(4)
    meas = frontal(-149.0 - yaw_deg + 2.0 * torch.randn(n, generator=g, dtype=torch.float64))
    return t, yaw_deg, meas, g


def test_a_still_mode_keeps_the_side_a_head_turn_told():
    """A talker standing behind the head at -149 deg (world); the head turns to -42 deg
    (3.0-3.6 s, no frames during it), after which the talker sits at -107 deg, 17 deg
    behind the axis, and the frames read -73 (the mirror). With one random walk of 12
    deg per sqrt(s) the belief has spread so far in the 0.8 s without frames that the
    frames after the turn start a new track that knows no side (p_front 0.5
    throughout); with a still mode (``still_walk_deg_s`` 3) the track keeps the frame,
    the product of the frames before and after the turn puts it behind the head, and it
    stays there for the 8 s of identical frames. A walker at 20 deg/s with the head still
    is followed within 6 deg either way (the moving row follows). Scripted too."""
    n = 120
    t, yaw_deg, meas, g = turn_away_from_a_talker_behind(n)
    valid = (t < 3.0) | (t >= 3.8)
    w = torch.full((n,), 0.8, dtype=torch.float64)
    yaw = torch.deg2rad(yaw_deg)
    opts = dict(speeds=2, birth_count=3, hold_s=5.0)
    off = run_tracker(t, meas, w, valid, yaw, **opts)
    on = run_tracker(t, meas, w, valid, yaw, still_walk_deg_s=3.0, **opts)
    after = t >= 3.8
    # without it the turn's evidence is lost: three frames later a new track, no side
    late = t >= 4.0
    assert off[late, 2].unique().tolist() == [2.0] and (off[late, 3] - 0.5).abs().max() < 0.05
    assert on[:, 2].max() == 1 and on[after, 3].max() < 0.02
    assert err_deg(on[after, 0], -107.0).abs().max() < 5.0
    # the walker, followed by the moving row
    truth = 20.0 * t.clamp(max=5.0)
    walk_meas = frontal(truth + 2.0 * torch.randn(n, generator=g, dtype=torch.float64))
    everywhere, still_head = torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.float64)
    for sw in (0.0, 3.0):
        out = run_tracker(t, walk_meas, w, everywhere, still_head, still_walk_deg_s=sw, **opts)
        assert err_deg(out[5:45, 0], truth[5:45]).abs().max() < 6.0
    # the module picks the two rows itself, and the scripted stream gives the same rows
    from dataclasses import replace

    from torchdoa.core.tracking import belief_speeds
    from torchdoa.io.config import Params

    p = replace(Params(), track_birth_count=3, track_hold_s=5.0, track_min_weight=0.3,
                track_still_walk_deg_s=3.0)
    assert belief_speeds(p) == 2 and belief_speeds(replace(p, track_still_walk_deg_s=0.0)) == 1
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw), on, "track_still_walk_deg_s")


def test_mirror_bins_against_the_mirrored_density():
    """``mirror_bins`` reads a smooth belief at ``2 yaw + pi - theta``: the density
    written down there, within linear interpolation's error between bins, and exactly a
    permutation of the bins at yaw 0 (bin ``k`` from bin ``179 - k`` of 360)."""
    from torchdoa.functional.tracking import bin_centres, mirror_bins

    grid = bin_centres(360)

    def density(theta):
        return torch.exp(5.0 * torch.cos(theta - 0.7)) + 0.5 * torch.exp(3.0 * torch.cos(theta + 2.0))

    belief = torch.stack([density(grid), density(grid + 1.0)])  # two rows
    for yaw in (0.3, -1.234, 2.9):
        got = mirror_bins(belief, torch.tensor(yaw, dtype=torch.float64))
        want = torch.stack([density(2 * yaw + math.pi - grid), density(2 * yaw + math.pi - grid + 1.0)])
        assert (got - want).abs().max() < 1e-3 * want.max()
    at_zero = mirror_bins(belief, torch.zeros((), dtype=torch.float64))
    assert torch.equal(at_zero, belief[:, 179 - torch.arange(360)])
    # batched yaws, one per stream
    yaws = torch.tensor([0.0, 0.3], dtype=torch.float64)
    both = mirror_bins(belief.expand(2, 2, 360), yaws)
    assert torch.equal(both[0], at_zero)
    assert torch.allclose(both[1], mirror_bins(belief, yaws[1]))


def test_the_reflection_keeps_each_sides_mass_at_any_yaw():
    """The exact reflection at the axis moves no belief from one side to the other: with
    ``reflect`` 1 each side's mass after the prediction is the mass before it, with 0 it
    is :func:`predict`'s, and with 0.5 halfway, at yaws on the half-bin lattice (where
    the mirror is a permutation of bins) and off it (34.4 deg puts the axis inside a bin,
    where the interpolated mirror alone leaked 1.4 % of the belief per step). A belief
    the same on both sides at yaw 0 moves as :func:`predict` moves it."""
    from torchdoa.functional.tracking import bin_centres, front_bins, predict, predict_within_sides, von_mises

    grid = bin_centres(360)
    sigma = torch.full((9,), 0.13, dtype=torch.float64)
    shift = torch.linspace(-0.1, 0.1, 9, dtype=torch.float64)
    kappa = torch.tensor(1.0 / math.radians(8.0) ** 2, dtype=torch.float64)
    for yaw_deg in (0.0, 35.0, 34.4, -12.3, 171.7):
        yaw = torch.tensor(math.radians(yaw_deg), dtype=torch.float64)
        front = front_bins(grid, yaw).to(torch.float64)
        for off_axis in (-10.0, 0.0, 4.0):
            centre = torch.tensor(math.radians(yaw_deg + 90.0 + off_axis), dtype=torch.float64)
            rows = torch.rand(9, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
            belief = rows * von_mises(grid, centre, kappa)
            belief = belief / belief.sum()
            before = float((belief * front).sum())
            plain = float((predict(belief, sigma, shift) * front).sum())
            for reflect in (0.0, 0.5, 1.0):
                out = predict_within_sides(belief, sigma, shift, yaw, grid,
                                           torch.tensor(reflect, dtype=torch.float64), torch.tensor(True))
                assert abs(float(out.sum()) - 1.0) < 1e-12
                assert abs(float((out * front).sum()) - (reflect * before + (1 - reflect) * plain)) < 1e-12
    symmetric = von_mises(grid, torch.tensor(math.pi / 2), kappa).expand(9, 360) / 9.0
    kept = predict_within_sides(symmetric, sigma, torch.zeros(9, dtype=torch.float64),
                                torch.zeros((), dtype=torch.float64), grid,
                                torch.tensor(1.0, dtype=torch.float64), torch.tensor(True))
    assert torch.allclose(kept, predict(symmetric, sigma, torch.zeros(9, dtype=torch.float64)), atol=1e-15)


def test_axis_reflect_keeps_the_side_a_head_turn_told():
    """A talker behind the head at -149 deg (world); the head turns to -42 deg (3.0-3.6
    s, frames throughout), after which the talker sits at -107 deg relative to the
    head, 17 deg behind the axis, read at -73, one frame in 0.8 s for 19 s. With the
    random walk alone, and with speeds, the belief the turn put behind the head leaks
    across the axis between the sparse frames and ``p_front`` climbs back towards 0.5
    (above 0.3 by the end); with ``axis_reflect`` 1 it stays behind the head (below
    0.02) and on the talker. With the head still it changes nothing: a walker at 20
    deg/s who crosses the axis gives the same rows either way. Scripted too."""
    n = 230
    t, yaw_deg, meas, g = turn_away_from_a_talker_behind(n)
    valid = (t < 4.0) | (torch.arange(n) % 8 == 0)
    w = torch.full((n,), 0.8, dtype=torch.float64)
    yaw = torch.deg2rad(yaw_deg)
    after = t >= 4.0
    for opts in (dict(speeds=1), dict(speeds=9, max_speed_deg_s=30.0)):
        off = run_tracker(t, meas, w, valid, yaw, hold_s=5.0, **opts)
        on = run_tracker(t, meas, w, valid, yaw, hold_s=5.0, axis_reflect=1.0, **opts)
        assert off[-1, 3] > 0.3
        assert on[:, 2].max() == 1 and on[after, 3].max() < 0.02
        assert err_deg(on[after, 0], -107.0).abs().max() < 8.0
    # the head still: a walker from -60 deg at 20 deg/s, across the axis at 7.5 s
    truth = -60.0 + 20.0 * t.clamp(max=10.0)
    walk = frontal(truth + 2.0 * torch.randn(n, generator=g, dtype=torch.float64))
    still = torch.zeros(n, dtype=torch.float64)
    everywhere = torch.ones(n, dtype=torch.bool)
    opts = dict(speeds=9, max_speed_deg_s=30.0)
    plain = run_tracker(t, walk, w, everywhere, still, **opts)
    kept = run_tracker(t, walk, w, everywhere, still, axis_reflect=1.0, **opts)
    assert torch.allclose(kept, plain, atol=1e-9, equal_nan=True)
    from dataclasses import replace

    from torchdoa.io.config import Params

    p = replace(Params(), track_birth_count=3, track_hold_s=5.0, track_min_weight=0.3,
                track_axis_reflect=1.0)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw),
                            run_tracker(t, meas, w, valid, yaw, hold_s=5.0, axis_reflect=1.0),
                            "track_axis_reflect")
    with pytest.raises(ValueError, match="track_axis_reflect"):
        replace(Params(), track_axis_reflect=1.5)


def test_the_pt2_tracker_reflects_at_the_axis_as_offline_while_the_head_turns(tmp_path):
    """The ``torch.export`` tracker program (which always takes the reflecting
    prediction, as it cannot branch on data) equals the offline tracker with speeds and
    ``axis_reflect`` over the head-turn stream of the test above, yaw input and all."""
    from dataclasses import replace

    from torchdoa.core.tracking import save_tracker_program
    from torchdoa.io.config import Params

    n = 80
    t, yaw_deg, meas, g = turn_away_from_a_talker_behind(n)
    valid = (t < 4.0) | (torch.arange(n) % 8 == 0)
    w = torch.full((n,), 0.8, dtype=torch.float64)
    yaw = torch.deg2rad(yaw_deg)
    p = replace(Params(), track_birth_count=3, track_hold_s=5.0, track_min_weight=0.3,
                track_max_speed_deg_s=30.0, track_axis_reflect=0.7, track_side_walk_deg_s=3.0,
                track_side_own=1.0)
    path = save_tracker_program(p, tmp_path / "track.pt2")
    m = torch.export.load(str(path)).module()
    from torchdoa.core.tracking import TalkerTracker

    state = TalkerTracker(p).initial_state()
    rows = []
    for i in range(n):
        out, *state = m(t[i], meas[i], w[i], valid[i], yaw[i], *state)
        rows.append(out)
    want = run_tracker(t, meas, w, valid, yaw, hold_s=5.0, speeds=9, max_speed_deg_s=30.0, axis_reflect=0.7,
                       side_walk_deg_s=3.0, side_own=1.0)
    assert torch.allclose(torch.stack(rows), want, equal_nan=True)


def test_track_figure_draws_p_front_beside_the_labels_side_and_the_yaw(tmp_path):
    """The track plot's lower panel holds the tracker's ``p_front`` (NaN while no track
    is active), the labels' side of the talker at the speech frames (1 in front, 0
    behind) and the head's yaw; ``estimate --track --plot`` writes it."""
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track
    from torchdoa.io.config import Params
    from torchdoa.io.dataset import example_path, load_dataset
    from torchdoa.io.plots import track_figure

    ds = load_dataset(example_path())
    rec = ds.recordings[0]
    params = Params(ear_distance_m=ds.ear_distance_m)
    track = Pipeline(params).estimate(rec.audio)
    cols = recording_track(track, rec, params)
    yaw = torch.linspace(0.0, 30.0, len(track), dtype=torch.float64)
    fig = track_figure(track, rec.labels, talker=cols, yaw_deg=yaw)
    top, low, yaw_ax = fig.axes
    lines = {ln.get_label(): ln for ln in low.get_lines()}
    got = lines["p_front (track)"].get_ydata()
    want = torch.where(cols[:, 4] > 0, cols[:, 3], torch.full_like(cols[:, 3], math.nan)).numpy()
    assert np.allclose(got, want, equal_nan=True) and np.isfinite(got).any()
    speech, truth = rec.labels.frames(track.times.double())
    side = lines["talker in front (labels)"].get_ydata()
    assert np.array_equal(side, (truth.abs() < math.pi / 2).double().numpy()[speech.numpy().astype(bool)])
    assert np.allclose(yaw_ax.get_lines()[0].get_ydata(), yaw.numpy())
    import matplotlib.pyplot as plt

    plt.close(fig)
    png = tmp_path / "t.png"
    audio = str(example_path() / f"{rec.id}.flac")
    done = subprocess.run([sys.executable, "-m", "torchdoa", "estimate", audio,
                           "--track", "--plot", str(png), "--out", str(tmp_path / "t.csv")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert png.stat().st_size > 10000


def test_coast_holds_a_walker_where_they_stopped_talking():
    """A talker walking at 15 deg/s for 3 s (0 -> 45 deg) who then pauses 3 s: with the
    constant-velocity model the track keeps walking through the pause; with ``coast_s``
    0.3 it moves for 0.3 s more and then holds its place (the talker was last heard at
    45 deg). While the talker talks the two are the same; scripted too."""
    from dataclasses import replace

    from torchdoa.io.config import Params

    n = 60
    t = torch.arange(n, dtype=torch.float64) * DT
    truth = (15.0 * t).clamp(max=45.0)
    valid = t < 3.0
    g = torch.Generator().manual_seed(2)
    meas = frontal(truth + 1.0 * torch.randn(n, generator=g, dtype=torch.float64))
    w = torch.full((n,), 0.8, dtype=torch.float64)
    yaw = torch.zeros(n, dtype=torch.float64)
    opts = dict(speeds=9, max_speed_deg_s=30.0, speed_tc_s=10.0, walk_deg_s=2.0, hold_s=5.0)
    walking = run_tracker(t, meas, w, valid, yaw, **opts)
    held = run_tracker(t, meas, w, valid, yaw, coast_s=0.3, **opts)
    talking = slice(0, 30)
    assert torch.allclose(walking[talking], held[talking], equal_nan=True)
    assert (held[30:, 4] == 1).all() and (walking[30:, 4] == 1).all()
    # the end of the pause: the walker's track has gone on by about 15 deg/s x 3 s
    assert err_deg(walking[-1, 0], 45.0) > 25.0
    # coasted 0.3 s at 15 deg/s: 4.5 deg past, then held
    assert err_deg(held[-1, 0], 45.0).abs() < 8.0
    assert (held[34:, 0] - held[34, 0]).abs().max() < 0.5
    p = replace(Params(), track_max_speed_deg_s=30.0, track_speed_tc_s=10.0, track_walk_deg_s=2.0,
                track_coast_s=0.3)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw), held, "track_coast_s")


def test_rejected_frames_the_track_expects_hold_it_up_to_the_support_time():
    """A talker at 25 deg whose frames pass the selection sparsely (two frames at 0 s,
    two at 1.2 s, two at 2.4 s), every frame between them rejected but still pointing at
    the talker; then a foley burst at -50 deg (two frames at 5.0 s) whose rejected frames
    after it point at the talker's old place, not at the burst; then, from 7.0 s, the
    talker's rejected frames alone for 3 s."""
    n = 100
    t = torch.arange(n, dtype=torch.float64) * DT
    truth = torch.full((n,), 25.0, dtype=torch.float64)
    truth[50:52] = -50.0
    valid = torch.zeros(n, dtype=torch.bool)
    valid[[0, 1, 12, 13, 24, 25, 50, 51]] = True
    t, meas, w, yaw = noisy_frames(truth, seed=4)
    opts = dict(birth_count=2, hold_s=5.0, confirm_s=3.0, young_hold_s=0.5, pause_birth_s=0.8)
    off = run_tracker(t, meas, w, valid, yaw, **opts)
    on = run_tracker(t, meas, w, valid, yaw, support_s=2.0, **opts)
    # without it: the young track dies 0.5 s after each pair, and each pair is a new one
    assert off[7, 4] == 0 and off[19, 4] == 0 and off[:30, 2].unique().tolist() == [0.0, 1.0, 2.0, 3.0]
    # with it: one track from the first frame to the burst, on the talker
    assert (on[1:50, 4] == 1).all() and on[1:50, 2].unique().tolist() == [1.0]
    assert err_deg(on[1:50, 0], 25.0).abs().max() < 5.0
    # the track is still young (followed 2.5 s < 3 s), so the last support counts from the
    # measurement at 2.5 s: the rejected frames hold it until 2.5 + 2.0 s, then its young
    # hold of 0.5 s; at 5.0 s it is gone and the burst starts track 2
    assert on[49, 4] == 1 and on[50, 4] == 1 and on[50, 2] == 2
    # the burst's rejected frames point elsewhere (at 25 deg): nothing holds track 2 past its
    # young hold, as without support
    assert (on[57:70, 4] == 0).all() and (off[57:70, 4] == 0).all()
    # off, the hold after the measured pairs is the young hold alone: 2.5 + 0.5 s
    assert off[30, 4] == 1 and off[31, 4] == 0
    # a frame rejected far from the track holds nothing: a track born at 0 s with every
    # rejected frame at -50 deg dies after its young hold, support or not
    far = meas.clone()
    far[~valid] = torch.deg2rad(torch.tensor(-50.0, dtype=torch.float64))
    lone = run_tracker(t, far, w, valid, yaw, support_s=2.0, **opts)
    assert lone[5, 4] == 1 and (lone[7:12, 4] == 0).all()
    from dataclasses import replace

    from torchdoa.io.config import Params

    p = replace(Params(), track_birth_count=2, track_hold_s=5.0, track_confirm_s=3.0,
                track_young_hold_s=0.5, track_pause_birth_s=0.8, track_support_s=2.0)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw), on, "track_support_s")


def test_only_rejected_frames_the_speech_detector_calls_speech_hold_the_track():
    """A burst of a non-speech sound at -50 deg: two frames pass the selection (2.0 s),
    and the sound goes on 1.5 s more, its frames rejected but pointing where it passed.
    Without the detector's say every such frame holds the burst's track (``support_s``);
    with it, the detector calls them no speech and the young track dies after its young
    hold, as without support; a talker's rejected frames it calls speech still hold."""
    n = 60
    t = torch.arange(n, dtype=torch.float64) * DT
    truth = torch.full((n,), -50.0, dtype=torch.float64)
    truth[40:] = 30.0
    valid = torch.zeros(n, dtype=torch.bool)
    valid[[20, 21, 40, 41]] = True
    t, meas, w, yaw = noisy_frames(truth, seed=5)
    speech = torch.zeros(n, dtype=torch.bool)
    speech[40:] = True  # the talker from 4.0 s
    opts = dict(birth_count=2, hold_s=5.0, confirm_s=3.0, young_hold_s=0.5, pause_birth_s=0.8, support_s=2.0)
    ungated = run_tracker(t, meas, w, valid, yaw, **opts)
    gated = run_tracker(t, meas, w, valid, yaw, speech=speech, **opts)
    plain = run_tracker(t, meas, w, valid, yaw, **{**opts, "support_s": 0.0})
    # ungated, the burst's rejected frames hold its track to their end (3.5 s) and past
    assert (ungated[21:36, 4] == 1).all()
    # gated, it dies 0.5 s after its last frame (2.1 s), as without support
    assert (gated[27:40, 4] == 0).all() and torch.equal(gated[:40, 4], plain[:40, 4])
    # the talker's rejected frames, called speech, hold the talker's track to the end
    assert (gated[41:, 4] == 1).all() and (plain[47:, 4] == 0).all()
    assert err_deg(gated[41:, 0], 30.0).abs().max() < 5.0
    # the scripted module takes the same say frame by frame
    from dataclasses import replace

    from torchdoa.core.tracking import TalkerTracker
    from torchdoa.io.config import Params

    p = replace(Params(), track_birth_count=2, track_hold_s=5.0, track_confirm_s=3.0,
                track_young_hold_s=0.5, track_pause_birth_s=0.8, track_support_s=2.0)
    m = torch.jit.script(TalkerTracker(p))
    state = m.initial_state()
    rows = []
    for i in range(n):
        o, state = m(t[i], meas[i], w[i], valid[i], yaw[i], state, speech[i])
        rows.append(o)
    assert torch.allclose(torch.stack(rows), gated, equal_nan=True)



def fan_in_the_head_and_a_turn():
    """A talker standing at -33 deg (world) speaks 0-6 s with the head still; a fan in the
    head reads 0 in every other frame between (rejected, weight 0.5) and passes the
    selection at 7.0-7.3 s; the head turns from 0 to -36 deg at 45 deg/s from 9.0 s, the
    talker speaks one frame mid-turn (9.3 s) and again from 12 s, straight ahead of the
    head now (reads 3). Frames every ``DT``, weight 0.8, 2 deg of noise (1 for the fan):
    times, readings, weights, valid flags and the yaw (rad)."""
    n = int(round(16.0 / DT))
    t = torch.arange(n, dtype=torch.float64) * DT
    yaw_deg = torch.clamp(-45.0 * (t - 9.0), -36.0, 0.0)
    g = torch.Generator().manual_seed(7)
    talker = frontal(-33.0 - yaw_deg + 2.0 * torch.randn(n, generator=g, dtype=torch.float64))
    fan = torch.deg2rad(torch.randn(n, generator=g, dtype=torch.float64))
    talks = (t < 6.0) | ((t - 9.3).abs() < DT / 2) | (t >= 12.0)
    valid = talks | ((t >= 7.0) & (t < 7.35))
    rejected_fan = ~valid & (torch.arange(n) % 2 == 0)
    w = torch.where(rejected_fan, torch.full((n,), 0.5, dtype=torch.float64),
                    torch.full((n,), 0.8, dtype=torch.float64))
    return t, torch.where(talks, talker, fan), w, valid, torch.deg2rad(yaw_deg)


def test_the_side_filter_keeps_the_talkers_side_past_a_fan_in_the_head():
    """The scene above, traced from a training head-turn scene: a new track's prior
    carried from the fan's track puts the talker's track born mid-turn behind the head,
    and every track after it stays there (``side_walk_deg_s`` 0). The side filter (3
    deg/sqrt(s)) keeps one talker belief through all of it, beside a belief of sources
    fixed to the head that the fan's rejected frames teach: the mid-turn frame's front
    hypothesis is where the talker was and its back one is not, so the track is put in
    front from that frame on (``p_front`` above 0.8, then 0.95) and on the talker. While
    the head stands still the two give the same rows, and a head that never turns gives
    the same rows throughout. Scripted too."""
    from dataclasses import replace

    from torchdoa.io.config import Params

    t, meas, w, valid, yaw = fan_in_the_head_and_a_turn()
    opts = dict(hold_s=1.0, pause_birth_s=1.0, confirm_s=1.5, young_hold_s=0.5, memory=0.75,
                keep_side=0.9, axis_reflect=1.0)
    chained = run_tracker(t, meas, w, valid, yaw, **opts)
    sided = run_tracker(t, meas, w, valid, yaw, side_walk_deg_s=3.0, **opts)
    still = t < 9.0
    assert torch.equal(chained[still].nan_to_num(-99.0), sided[still].nan_to_num(-99.0))
    mid, later = int(round(9.3 / DT)), t >= 12.0
    assert float(chained[mid, 0]) < -90.0 and float(chained[mid, 3]) < 0.5
    assert (chained[later, 0].abs() > 90.0).all()
    assert abs(float(sided[mid, 0]) - (-33.0 + 36.0 * 0.3 / 0.8)) < 12.0 and float(sided[mid, 3]) > 0.8
    assert err_deg(sided[later, 0], 3.0).abs().max() < 8.0 and sided[later, 3].min() > 0.95
    head_still = torch.zeros_like(yaw)
    plain = run_tracker(t, meas, w, valid, head_still, **opts)
    filtered = run_tracker(t, meas, w, valid, head_still, side_walk_deg_s=3.0, **opts)
    assert torch.equal(plain.nan_to_num(-99.0), filtered.nan_to_num(-99.0))
    p = replace(Params(), track_birth_count=3, track_hold_s=1.0, track_min_weight=0.3,
                track_pause_birth_s=1.0, track_confirm_s=1.5, track_young_hold_s=0.5,
                track_memory=0.75, track_keep_side=0.9, track_axis_reflect=1.0, track_side_walk_deg_s=3.0)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw),
                            run_tracker(t, meas, w, valid, yaw, side_walk_deg_s=3.0, min_weight=0.3, **opts),
                            "track_side_walk_deg_s")


def walker_through_two_turns():
    """Traced from a closed-loop head-turn scene: a talker walking at -25 deg/s in the
    world from 60 deg (5-14.6 s, a frame every 0.306 s, weight 0.6, 2 deg of noise;
    frames beyond 78 deg rejected, as the lag range pins them), the head turning -36.7
    deg at 9.43-9.9 s and -20 deg at 11.69-11.95 s. Times, measurements, weights, valid
    flags, yaw (rad), and the talker's azimuth relative to the head (deg)."""
    t = torch.arange(0.0, 16.0, 0.306, dtype=torch.float64)
    knots_t = torch.tensor([0.0, 9.43, 9.9, 11.69, 11.95, 16.0], dtype=torch.float64)
    knots_y = torch.tensor([0.0, 0.0, -36.7, -36.7, -56.7, -56.7], dtype=torch.float64)
    yaw_deg = torch.from_numpy(np.interp(t.numpy(), knots_t.numpy(), knots_y.numpy()))
    rel = err_deg(60.0 - 25.0 * (t - 5.0) - yaw_deg, 0.0)
    g = torch.Generator().manual_seed(0)
    meas = frontal(rel + 2.0 * torch.randn(t.shape, generator=g, dtype=torch.float64))
    valid = (t > 5.0) & (t < 14.6) & (torch.rad2deg(meas).abs() < 78.0)
    return t, meas, torch.full_like(t, 0.6), valid, torch.deg2rad(yaw_deg), rel


def test_side_own_keeps_a_walkers_side_the_track_is_sure_of():
    """The side filter's talker belief walks without speeds, so it loses a walker that
    the tracker's constant-velocity rows follow: after the second turn its odds alone
    (``side_own`` 0) put a track that is sure it is in front (and on the talker) behind
    the head, on the talker's mirror, where the two filters' odds multiplied (``side_own``
    1) keep it in front and on the talker.
    The joint odds are the product of each filter's, computed here from each run's own
    ``p_front`` (the tracker's alone, without the filter) and the filter's alone. A head
    that never turns gives the same rows whatever ``side_own``. Scripted too."""
    from dataclasses import replace

    from torchdoa.io.config import Params

    t, meas, w, valid, yaw, rel = walker_through_two_turns()
    opts = dict(walk_deg_s=9.0, still_walk_deg_s=1.0, max_speed_deg_s=40.0, speed_tc_s=3.2, coast_s=0.55,
                axis_reflect=1.0, memory=0.75, keep_side=0.9, hold_s=5.0, side_walk_deg_s=3.0)
    own = run_tracker(t, meas, w, valid, yaw, speeds=9, **{**opts, "side_walk_deg_s": 0.0})
    alone = run_tracker(t, meas, w, valid, yaw, speeds=9, **opts)
    joint = run_tracker(t, meas, w, valid, yaw, speeds=9, side_own=1.0, **opts)
    # after the second turn, before the talker reaches the interaural axis (rel -90 at 13.2 s)
    after = (t > 12.0) & (t < 12.9)
    assert (rel[after].abs() < 90.0).all() and own[after, 3].min() > 0.99
    assert err_deg(own[after, 0], rel[after]).abs().max() < 8.0
    # the side filter alone puts the track behind the head, on the talker's mirror
    assert alone[after, 3].min() < 0.5 and (alone[after, 0].abs() > 90.0).any()
    assert joint[after, 3].min() > 0.95 and err_deg(joint[after, 0], rel[after]).abs().max() < 8.0
    told = (alone[:, 4] > 0) & ((alone[:, 3] - 0.5).abs() > 0.05) & (own[:, 3] != alone[:, 3])
    po, ps = own[told, 3], alone[told, 3]
    assert told.sum() > 10
    assert torch.allclose(joint[told, 3], ps * po / (ps * po + (1 - ps) * (1 - po)), atol=1e-9)
    still = torch.zeros_like(yaw)
    plain = run_tracker(t, meas, w, valid, still, speeds=9, **opts)
    multiplied = run_tracker(t, meas, w, valid, still, speeds=9, side_own=1.0, **opts)
    assert torch.equal(plain.nan_to_num(-99.0), multiplied.nan_to_num(-99.0))
    p = replace(Params(), track_walk_deg_s=9.0, track_still_walk_deg_s=1.0, track_max_speed_deg_s=40.0,
                track_speed_tc_s=3.2, track_coast_s=0.55, track_axis_reflect=1.0, track_memory=0.75,
                track_keep_side=0.9, track_hold_s=5.0, track_side_walk_deg_s=3.0, track_side_own=1.0,
                track_min_weight=0.3)
    want = run_tracker(t, meas, w, valid, yaw, speeds=9, min_weight=0.3, side_own=1.0, **opts)
    scripted_rows_and_bound(p, (t, meas, w, valid, yaw), want, "track_side_own")
