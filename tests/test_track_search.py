"""The tracker's options as tensors (many parameter sets in one run), its
constant-velocity model, and ``optimize --method track``: each fold's choice against a
brute-force recount through the single-stream module."""
import json
import math
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import tomllib
import torch

from torchdoa.functional.tracking import run_tracker

ROOT = Path(__file__).resolve().parents[1]


def sparse_stream(truth_deg, every, noise_deg, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = truth_deg.numel()
    t = torch.arange(n, dtype=torch.float64) * 0.1
    meas = torch.deg2rad(truth_deg + noise_deg * torch.randn(n, generator=g, dtype=torch.float64))
    ok = torch.arange(n) % every == 0
    return t, meas, torch.full((n,), 0.8, dtype=torch.float64), ok, torch.zeros(n, dtype=torch.float64)


def test_batched_options_equal_one_run_per_parameter_set():
    truth = torch.cat([torch.full((40,), 30.0), torch.linspace(30, -40, 60),
                       torch.full((40,), 70.0)]).double()
    t, az, w, ok, yaw = sparse_stream(truth, 2, 3.0)
    sets = [dict(walk_deg_s=5.0, meas_std_deg=4.0, gate=2.0, hold_s=1.0, max_speed_deg_s=0.0),
            dict(walk_deg_s=30.0, meas_std_deg=10.0, gate=5.0, hold_s=6.0, max_speed_deg_s=40.0,
                 speed_tc_s=0.5, pause_birth_s=0.15, keep_side=0.5),
            dict(walk_deg_s=12.0, min_weight=0.9, birth_window_s=0.5, birth_gate_deg=5.0,
                 max_speed_deg_s=20.0, confirm_s=2.0, young_hold_s=0.3, coast_s=0.4, young_yield=1.0,
                 revive_s=1.0, still_walk_deg_s=3.0, axis_reflect=1.0, side_walk_deg_s=3.0, side_own=1.0)]
    keys = sorted({k for s in sets for k in s})
    from torchdoa.functional.tracking import DEFAULT_OPTIONS

    batched = {k: torch.tensor([s.get(k, DEFAULT_OPTIONS[k]) for s in sets]).unsqueeze(-1) for k in keys}
    # the second stream's head turns, so the reflection at the axis has a side to keep
    yaws = torch.stack([yaw, torch.linspace(0.0, 0.8, t.numel(), dtype=torch.float64)])
    out = run_tracker(t.expand(2, -1), az.expand(2, -1), w.expand(2, -1), ok.expand(2, -1),
                      yaws, speeds=9, **batched)
    assert out.shape == (3, 2, t.numel(), 6)
    for i, s in enumerate(sets):
        for r in range(2):
            alone = run_tracker(t, az, w, ok, yaws[r], speeds=9, **s)
            assert torch.allclose(out[i, r], alone, equal_nan=True)
    # the sets differ, so the test compares something
    assert not torch.allclose(out[0, 0], out[1, 0], equal_nan=True)


def test_the_constant_velocity_model_follows_a_fast_talker_the_random_walk_lags():
    # 35 deg/s for 4 s, a measurement every 0.3 s: a random walk of 12 deg/sqrt(s) falls
    # behind, the speeds up to 60 deg/s predict where the talker has gone
    truth = (-70.0 + 35.0 * torch.arange(41, dtype=torch.float64) * 0.1)
    t, az, w, ok, yaw = sparse_stream(truth, 3, 1.0)
    walk = run_tracker(t, az, w, ok, yaw, walk_deg_s=12.0, gate=1.0, birth_count=2)
    moving = run_tracker(t, az, w, ok, yaw, walk_deg_s=12.0, gate=1.0, birth_count=2, speeds=9,
                         max_speed_deg_s=60.0, speed_tc_s=3.0)
    late = slice(15, None)  # after the speed has been seen
    err_walk = (walk[late, 0] - truth[late]).abs()
    err_moving = (moving[late, 0] - truth[late]).abs()
    assert bool((walk[late, 4] == 1).all()) and bool((moving[late, 4] == 1).all())
    assert float(err_moving.mean()) < 0.5 * float(err_walk.mean())
    assert float(err_moving.max()) < 6.0


def test_unknown_tracker_options_are_refused():
    t, az, w, ok, yaw = sparse_stream(torch.zeros(5, dtype=torch.float64), 1, 0.0)
    with pytest.raises(TypeError, match="walk_deg"):
        run_tracker(t, az, w, ok, yaw, walk_deg=3.0)


def test_scripted_constant_velocity_tracker_equals_the_offline_run():
    from torchdoa.core.tracking import TalkerTracker
    from torchdoa.io.config import Params

    p = replace(Params(), track_max_speed_deg_s=40.0, track_speed_tc_s=1.0, track_walk_deg_s=8.0)
    truth = torch.linspace(-50, 50, 60, dtype=torch.float64)
    t, az, w, ok, yaw = sparse_stream(truth, 2, 2.0)
    m = torch.jit.script(TalkerTracker(p))
    state = m.initial_state()
    assert state[0].shape == (9, 360)
    rows = []
    for i in range(t.numel()):
        o, state = m(t[i], az[i], w[i], ok[i], yaw[i], state)
        rows.append(o)
    offline = run_tracker(t, az, w, ok, yaw, speeds=9, walk_deg_s=8.0, max_speed_deg_s=40.0, speed_tc_s=1.0)
    assert torch.allclose(torch.stack(rows), offline, equal_nan=True)


def test_the_space_file_is_the_default_space_and_bad_entries_are_refused():
    from torchdoa.tuning.track import DEFAULT_SPACE, TrackSpace, load_track_space

    assert load_track_space(ROOT / "configs" / "track_space.toml") == DEFAULT_SPACE
    with pytest.raises(ValueError, match="not a tracker option"):
        TrackSpace.from_dict({"walk": [1.0, 2.0]})
    with pytest.raises(ValueError, match="low <= high"):
        TrackSpace.from_dict({"gate": [5.0, 1.0]})
    with pytest.raises(ValueError, match="come together"):
        TrackSpace.from_dict({"low": [1.0, 2.0]})
    with pytest.raises(ValueError, match="unknown frame selector"):
        TrackSpace.from_dict({"voice": ["srmr+nothing"]})
    with pytest.raises(ValueError, match="p > 0.5"):
        from torchdoa.io.config import Params
        from torchdoa.tuning.track import sample_candidates

        sample_candidates(TrackSpace.from_dict({"low": [1.0, 2.0], "width": [2.0, 3.0],
                                                "voice": ["srmr", "silero"]}), 3, Params())


def test_the_search_draws_the_selector_and_scores_each_with_its_own_frames():
    """With a ``voice`` list the candidates take selectors from it, and each candidate's
    metrics are those of the pipeline and the tracker run on its own selector."""
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track, score_recording_track
    from torchdoa.io.config import Params
    from torchdoa.io.dataset import example_path, load_dataset
    from torchdoa.tuning.track import DEFAULT_SPACE, evaluate_candidates, sample_candidates

    recs = load_dataset(example_path()).recordings
    base = Params(ear_distance_m=0.18, min_confidence=1.5)
    space = replace(DEFAULT_SPACE, frame_s=(0.2,), step=(0.5,), voice=("srmr", "srmr+confidence"))
    cands = sample_candidates(space, 7, base, seed=1)
    assert {c.voice for c in cands[1:]} == {"srmr", "srmr+confidence"}
    metrics = evaluate_candidates(cands, recs)
    for cand, got in zip(cands, metrics, strict=True):
        tracks = Pipeline(cand).evaluate(recs).tracks
        for tr, rec, m in zip(tracks, recs, got, strict=True):
            ref = score_recording_track(recording_track(tr, rec, cand), tr.times, rec,
                                        good=tr.good, azimuth=tr.azimuth)
            assert math.isfinite(ref["uncovered_before_measurement"])
            for k, v in ref.items():
                assert (math.isnan(v) and math.isnan(m[k])) or m[k] == pytest.approx(v, abs=1e-9)


def test_one_candidate_is_the_base_alone():
    """``--candidates 1`` scores the config's own tracker: the base and nothing drawn
    (torch's Sobol engine refuses a draw of 0, which this used to ask for); 0 is refused."""
    from torchdoa.io.config import Params
    from torchdoa.tuning.track import DEFAULT_SPACE, sample_candidates

    base = Params(ear_distance_m=0.18, track_walk_deg_s=7.0)
    assert sample_candidates(DEFAULT_SPACE, 1, base) == [base]
    two = sample_candidates(DEFAULT_SPACE, 2, base)
    assert two[0] == base and two[1] != base
    with pytest.raises(ValueError, match="at least one candidate"):
        sample_candidates(DEFAULT_SPACE, 0, base)


@pytest.mark.parametrize("false_weight,front_back_weight,extra",
                         [(1.0, 0.0, False), (4.0, 0.0, False), (1.0, 3.0, True)])
def test_each_fold_takes_the_candidate_best_on_its_training_recordings(false_weight, front_back_weight,
                                                                       extra):
    """The batched search's metrics against each candidate run alone through the pipeline
    and the single-stream tracker module, and each fold's choice against the argmin of
    the recount over its training recordings (with ``extra`` recordings, one with a head
    turn, in every fold's training and never held out)."""
    from dataclasses import replace

    from torchdoa.core.pipeline import Pipeline
    from torchdoa.core.tracking import recording_track, score_recording_track
    from torchdoa.io.config import Params
    from torchdoa.io.dataset import Labels, YawTrack, example_path, load_dataset
    from torchdoa.tuning.track import DEFAULT_SPACE, track_search

    recs = load_dataset(example_path()).recordings
    more = []
    if extra:
        # the first recording again, its head turning 40 deg right at 10 s, labelled as a
        # talker who stays put in the world (the audio does not turn: this checks the
        # search's bookkeeping, not the tracker)
        turn = YawTrack(torch.tensor([0.0, 10.0, 10.8], dtype=torch.float64),
                        torch.tensor([0.0, 0.0, -40.0], dtype=torch.float64))
        lab = recs[0].labels
        lab = Labels(lab.start_s, lab.end_s, lab.azimuth_start_deg - turn.at(lab.start_s),
                     lab.azimuth_end_deg - turn.at(lab.end_s))
        more = [replace(recs[0], id="turning", yaw=turn, labels=lab)]
    base = Params(ear_distance_m=0.18)
    folds = [[i] for i in range(len(recs))]
    res = track_search(recs, base, DEFAULT_SPACE, n=6, folds=folds, seed=3, false_weight=false_weight,
                       front_back_weight=front_back_weight, extra=more)
    assert res.candidates[0] == base and len({(c.frame_s, c.step) for c in res.candidates}) > 1
    everything = recs + more
    recount = []
    for cand in res.candidates:
        tracks = Pipeline(cand).evaluate(everything).tracks
        per = [score_recording_track(recording_track(tr, rec, cand), tr.times, rec, good=tr.good,
                                     azimuth=tr.azimuth)
               for tr, rec in zip(tracks, everything, strict=True)]
        recount.append(per)
    for c in range(len(res.candidates)):
        for r in range(len(everything)):
            for k, v in recount[c][r].items():
                got = res.metrics[c][r][k]
                assert (math.isnan(v) and math.isnan(got)) or got == pytest.approx(v, abs=1e-9), (c, r, k)
    if extra:  # the turning copy is scored after its turn; the others have no turn
        assert all(math.isfinite(m[-1]["front_back_after_turn"]) for m in recount)
        assert all(math.isnan(m[0]["front_back_after_turn"]) for m in recount)
        assert all(math.isfinite(m[-1]["front_back_resolved"]) for m in recount)

    def cost(m):
        fb = m["front_back_resolved"]
        return ((1 - m["coverage"]) + false_weight * m["false_track_frac"]
                + (front_back_weight * fb if math.isfinite(fb) else 0.0))

    w = [rec.weight for rec in everything]
    for held in folds:
        train = [r for r in range(len(everything)) if r not in held]
        costs = [sum(w[r] * cost(m[r]) for r in train) for m in recount]
        assert costs[res.chosen[held[0]]] == pytest.approx(min(costs))
    assert sorted(res.chosen) == list(range(len(recs)))  # the extra one is never held out
    assert res.held_out()[0] == res.metrics[res.chosen[0]][0]


def test_optimize_track_writes_a_config_that_evaluate_scores_the_same(tmp_path):
    cfg = tmp_path / "tracked.toml"
    run = [sys.executable, "-m", "torchdoa", "optimize", "--method", "track", "--candidates", "4",
           "--no-progress", "--json", "--write-config", str(cfg)]
    done = subprocess.run(run, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["validation"]["scheme"] == "auto" and len(report["validation"]["folds"]) == 3
    with open(cfg, "rb") as f:
        written = tomllib.load(f)["params"]
    assert written["track"] is True
    # the ear distance came from the dataset, so the file leaves it to the dataset it is used on
    assert "ear_distance_m" not in written and "The ear distance is left out" in cfg.read_text()
    done = subprocess.run([sys.executable, "-m", "torchdoa", "evaluate", "--config", str(cfg), "--json"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    ev = json.loads(done.stdout)
    for key, value in report["in_sample"]["track"].items():
        assert ev["track"][key] == pytest.approx(value, abs=1e-9), key


def test_optimize_track_with_train_extra_reports_the_cost_it_minimises(tmp_path):
    """With --train-extra the choice is made on the dataset's recordings and the extra
    ones together: the report's ``track_cost_with_extra`` is that weighted cost,
    recomputed here from the per-recording metrics it reports (the dataset's and the
    extra's, each with its weight), and the choice's is at most the --config's (its
    first candidate). The written config's header names both, and extra sets that share
    their ids (as simulated scene sets do) report every recording, keyed by its set."""
    from torchdoa.io.dataset import example_path, load_dataset
    from torchdoa.tuning.track import track_cost

    # two extra sets with the same ids, as simulated scene sets have
    copy = tmp_path / "copy"
    shutil.copytree(example_path(), copy)
    run = [sys.executable, "-m", "torchdoa", "optimize", "--method", "track", "--candidates", "4",
           "--validate", "none", "--front-back-weight", "1", "--train-extra", str(example_path()),
           "--train-extra", str(copy), "--no-progress", "--json", "--write-config", str(tmp_path / "t.toml")]
    done = subprocess.run(run, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    recs = load_dataset(example_path()).recordings
    # the written file says what the choice was made on
    assert f"on all {len(recs)} recordings and the {2 * len(recs)} of --train-extra (in-sample)" in \
        (tmp_path / "t.toml").read_text()
    # each extra recording reported once, under its set's path
    assert sorted(report["train_extra"]["recordings"]) == sorted(
        f"{d}/{r.id}" for d in (example_path(), copy) for r in recs)
    weights = {r.id: r.weight for r in recs}
    def numbers(m):  # the JSON writes NaN as "nan"
        return {k: float(v) for k, v in m.items()}

    rows = [(weights[i.rsplit("/", 1)[-1]], numbers(m)) for part in ("in_sample", "train_extra")
            for i, m in report[part]["recordings"].items()]
    want = sum(w * track_cost(m, 1.0, 1.0) for w, m in rows) / sum(w for w, _ in rows)
    assert report["best"]["track_cost_with_extra"] == pytest.approx(want, abs=1e-12)
    assert report["best"]["track_cost_with_extra"] <= report["base"]["track_cost_with_extra"] + 1e-12
    # the dataset's own cost, beside it, counts its recordings alone
    own = [(weights[i], numbers(m)) for i, m in report["in_sample"]["recordings"].items()]
    assert report["best"]["track_cost"] == pytest.approx(
        sum(w * track_cost(m, 1.0, 1.0) for w, m in own) / sum(w for w, _ in own), abs=1e-12)


def subset_copy(src, dst, ids):
    """The dataset ``src`` with only the recordings ``ids``, written to ``dst``: another
    set, whose choice on its own differs from the whole's."""
    shutil.copytree(src, dst)
    meta = json.loads((Path(dst) / "dataset.json").read_text())
    meta["recordings"] = [r for r in meta["recordings"] if r["id"] in ids]
    (Path(dst) / "dataset.json").write_text(json.dumps(meta))


def test_optimize_track_validate_sets_holds_out_each_set(tmp_path):
    """``--validate sets``: each set (the dataset, each --train-extra) is scored under the
    choice made on the others. Two one-recording sets of the example (r01, r03; what is
    chosen on r03 costs r01 0.61 where the choice on both costs it 0.10), recomputed by
    hand for the dataset's fold: the search on the other set alone (the same candidates:
    the same base and seed) writes its choice, and that config scored on the dataset
    (``--candidates 1``) gives the fold's held-out cost. Sets that are not different are
    refused."""
    from torchdoa.io.dataset import example_path

    home, other = tmp_path / "r01", tmp_path / "r03"
    subset_copy(example_path(), home, {"r01"})
    subset_copy(example_path(), other, {"r03"})
    common = [sys.executable, "-m", "torchdoa", "optimize", "--method", "track", "--front-back-weight", "1",
              "--no-progress", "--json", "--candidates"]

    def run(*args):
        done = subprocess.run(common + list(args), capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout)

    report = run("6", str(home), "--train-extra", str(other), "--validate", "sets")
    v = report["validation"]
    assert v["scheme"] == "sets" and v["folds"] == [str(home), str(other)]
    assert [s["recordings"] for s in v["sets"]] == [1, 1]
    assert sorted(v["held_out"]["recordings"]) == sorted(["r01", f"{other}/r03"])
    chosen = str(tmp_path / "c.toml")
    on_other = run("6", str(other), "--validate", "none", "--write-config", chosen)
    scored = run("1", str(home), "--config", chosen, "--validate", "none")
    fold = v["sets"][0]
    assert fold["held_out_cost"] == pytest.approx(scored["base"]["track_cost"], abs=1e-9)
    assert fold["chosen"]["track_walk_deg_s"] == pytest.approx(on_other["best"]["params"]["track_walk_deg_s"])
    assert fold["base_cost"] == pytest.approx(report["base"]["track_cost"], abs=1e-12)
    # the fold's choice is not the choice on all, so the check above can tell them apart
    assert abs(fold["held_out_cost"] - fold["in_sample_cost"]) > 0.1
    # over both recordings under their folds' choices: r01 weighs 1, r03 2
    assert v["held_out"]["track_cost"] == pytest.approx(
        (v["sets"][0]["held_out_cost"] + 2 * v["sets"][1]["held_out_cost"]) / 3, abs=1e-12)
    refused = subprocess.run(common + ["2", str(home), "--train-extra", str(home), "--validate", "sets"],
                             capture_output=True, text=True, timeout=600)
    assert refused.returncode != 0 and "different sets" in refused.stderr


def test_the_functional_defaults_are_the_params_defaults():
    # functional/ cannot import io/, so run_tracker keeps its own copy of the defaults
    from torchdoa.functional.tracking import DEFAULT_OPTIONS, TRACK_OPTIONS
    from torchdoa.io.config import Params

    assert set(DEFAULT_OPTIONS) == set(TRACK_OPTIONS)
    assert DEFAULT_OPTIONS == {k: getattr(Params(), "track_" + k) for k in TRACK_OPTIONS}


def _turning_scene(rec):
    """A training scene for the tracker search: ``rec``'s audio under labels mirrored
    behind the head (an ITD cannot tell them apart) and a 30 deg head turn at 8-10 s, so
    its front-back share after the turn is finite and enters the cost."""
    from torchdoa.functional.metrics import mirror_azimuth
    from torchdoa.io.dataset import Labels, Recording, YawTrack

    rows = torch.tensor(rec.labels.rows(), dtype=torch.float64)
    rows[:, 2:] = torch.rad2deg(mirror_azimuth(torch.deg2rad(rows[:, 2:])))
    yaw = YawTrack(torch.tensor([8.0, 10.0], dtype=torch.float64),
                   torch.tensor([0.0, 30.0], dtype=torch.float64))
    return Recording("turn", rec.audio, rec.sample_rate, Labels.from_rows(rows.tolist()), weight=2.0,
                     yaw=yaw)


@pytest.mark.parametrize("false_weight,with_extra", [(1.0, False), (4.0, True)])
def test_compare_searches_the_tracker_inside_each_fold(false_weight, with_extra):
    """compare --track-candidates: fold i scores every candidate on the training
    recordings selected by fold i's own thresholds and gate (fitted by hand here, the
    frames through the pipeline, each candidate through the single-stream module), takes
    the lowest sigma-weighted cost, and reports recording i under it. With a training
    scene (--track-extra) the fold's rule selects its frames too, never fitted on it, and
    its front-back share after the turn enters the cost with --front-back-weight."""
    from torchdoa import Params, Pipeline, load_dataset
    from torchdoa.core.tracking import recording_track, score_recording_track
    from torchdoa.dataset import example_path
    from torchdoa.experiments.compare import compare_weightings, gate_inputs
    from torchdoa.tuning.thresholds import fit_gated_without, track_frames
    from torchdoa.tuning.track import TRACKER_SPACE, sample_candidates, weighted_cost

    ds = load_dataset(example_path())
    recs = ds.recordings
    extra = [_turning_scene(recs[2])] if with_extra else []
    fb_weight = 2.0 if with_extra else 0.0
    base = Params(ear_distance_m=ds.ear_distance_m, step=0.5, voice="srmr+confidence",
                  confidence_timing="own", timing="scot", frame_s=0.2, track_min_weight=0.0)
    n = 4
    (row,) = compare_weightings(recs, base, ["scot"], [0.2], fit_min_confidence=True,
                                track=True, track_candidates=n, track_seed=3,
                                false_weight=false_weight, track_extra=extra,
                                front_back_weight=fb_weight)
    candidates = sample_candidates(TRACKER_SPACE, n, base, 3)
    assert candidates[0] == base
    ratios, gates = gate_inputs(base, recs)
    weights = torch.tensor([r.weight for r in recs], dtype=torch.float64)
    frames = [track_frames(Pipeline(base, r.sample_rate).estimate(r.audio), r) for r in recs]
    speech, sq = [f["speech"] for f in frames], [f["error"].square() for f in frames]
    everything = recs + extra
    picks = set()
    for i, held in enumerate(recs):
        low, high, c = fit_gated_without(i, ratios, gates, speech, sq, weights, 0.2, "joint")
        fold = base.replace(low=low, high=min(high, 1e9), min_confidence=c)
        tracks = [Pipeline(fold, r.sample_rate).estimate(r.audio) for r in everything]
        metrics = [[score_recording_track(recording_track(tr, r, cand), tr.times, r, good=tr.good,
                                          azimuth=tr.azimuth)
                    for tr, r in zip(tracks, everything, strict=True)] for cand in candidates]
        if with_extra:
            assert all(math.isfinite(m[-1]["front_back_after_turn"]) for m in metrics)
        others = [j for j in range(len(everything)) if j != i]
        costs = [weighted_cost(m, [r.weight for r in everything], others, false_weight, fb_weight)
                 for m in metrics]
        pick = min(range(n), key=costs.__getitem__)
        picks.add(pick)
        assert row.track_options_by_recording[held.id]["track_hold_s"] == candidates[pick].track_hold_s
        assert row.track_by_recording[held.id] == pytest.approx(metrics[pick][i], rel=1e-4, abs=1e-9,
                                                                nan_ok=True)
    assert picks != {0}  # the search moved off the given options somewhere


def test_compare_track_flags_on_the_command_line(capsys):
    """compare --track-candidates writes each fold's chosen options and held-out track
    metrics in --json; --track without --weightings, or a negative count, is refused."""
    from torchdoa.cli import main

    args = ["compare", "--weightings", "scot", "--frames", "0.2", "--step", "0.5", "--no-progress"]
    assert main(args + ["--track-candidates", "2", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["rows"]
    assert sorted(row["track_options_by_recording"]) == sorted(row["track_by_recording"]) == [
        "r01", "r03", "r05"]
    assert set(row["track"]) >= {"coverage", "false_track_frac", "rmse_deg"}
    assert main(["compare", "--track", "--no-progress"]) == 2
    assert "give --weightings" in capsys.readouterr().err
    assert main(args + ["--track-candidates", "-1"]) == 2
    assert "--track-candidates must be >= 0" in capsys.readouterr().err
    assert main(args + ["--front-back-weight", "1"]) == 2
    assert "--front-back-weight shape the per-fold tracker search" in capsys.readouterr().err
    assert main(args + ["--track-candidates", "2", "--front-back-weight", "-1"]) == 2
    assert "--front-back-weight must be >= 0" in capsys.readouterr().err
    space = str(Path(__file__).parents[1] / "configs" / "track_space_consistent.toml")
    assert main(args + ["--track-space", space]) == 2
    assert "give --track-candidates N" in capsys.readouterr().err
    framed = str(Path(__file__).parents[1] / "configs" / "track_space.toml")
    assert main(args + ["--track-candidates", "2", "--track-space", framed]) == 2
    assert "leave out frame_s, step, low, width" in capsys.readouterr().err


def test_compare_write_config_deploys_the_tracker_the_folds_rule_picks_on_all(tmp_path, capsys):
    """compare --write-config --track-candidates N: the written tracker is the candidate
    with the lowest track cost on every recording, under the thresholds and gate fitted
    on every recording (worked out here without the search's code: each candidate's
    tracker run on the deployed pipeline's frames), and evaluate --config scores it as
    the search did."""
    from torchdoa import Params, Pipeline, load_dataset
    from torchdoa.cli import main
    from torchdoa.core.tracking import recording_track, score_recording_track
    from torchdoa.dataset import example_path
    from torchdoa.experiments.compare import gate_inputs
    from torchdoa.functional.tracking import TRACK_OPTIONS
    from torchdoa.io.config import load_params
    from torchdoa.tuning.thresholds import fit_gated_thresholds, track_frames
    from torchdoa.tuning.track import TRACKER_SPACE, sample_candidates, track_cost

    out = tmp_path / "tracked.toml"
    n, seed = 6, 1
    assert main(["compare", "--weightings", "scot", "--frames", "0.2", "--step", "0.5",
                 "--voice", "srmr+confidence", "--confidence-timing", "own", "--track-min-weight", "0",
                 "--fit-min-confidence", "--track-candidates", str(n), "--track-seed", str(seed),
                 "--false-weight", "2", "--write-config", str(out), "--no-progress", "--json"]) == 0
    held = json.loads(capsys.readouterr().out)["rows"][0]["track"]
    written = load_params(out)
    ds = load_dataset(example_path())
    recs = ds.recordings
    base = Params(ear_distance_m=ds.ear_distance_m, step=0.5, voice="srmr+confidence",
                  confidence_timing="own", timing="scot", frame_s=0.2, track_min_weight=0.0)
    ratios, gates = gate_inputs(base, recs)
    frames = [track_frames(Pipeline(base, r.sample_rate).estimate(r.audio), r) for r in recs]
    weights = torch.tensor([r.weight for r in recs], dtype=torch.float64)
    low, high, c = fit_gated_thresholds(ratios, gates, [f["speech"] for f in frames],
                                        [f["error"].square() for f in frames], weights, 0.2, "joint")
    deployed = base.replace(low=low, high=min(high, 1e9), min_confidence=c)
    assert (written.low, written.min_confidence) == pytest.approx((deployed.low, c))
    tracks = [Pipeline(deployed, r.sample_rate).estimate(r.audio) for r in recs]
    candidates = sample_candidates(TRACKER_SPACE, n, base, seed)
    costs, metrics = [], []
    for cand in candidates:
        m = [score_recording_track(recording_track(tr, r, cand), tr.times, r, good=tr.good,
                                   azimuth=tr.azimuth) for tr, r in zip(tracks, recs, strict=True)]
        metrics.append(m)
        costs.append(sum(r.weight * track_cost(x, 2.0) for r, x in zip(recs, m, strict=True)))
    pick = min(range(n), key=costs.__getitem__)
    assert pick != 0  # the deployed tracker is not simply the given one
    for k in list(TRACK_OPTIONS) + ["birth_count"]:
        assert getattr(written, f"track_{k}") == pytest.approx(getattr(candidates[pick], f"track_{k}")), k
    assert written.track
    text = out.read_text()
    assert f"--track-candidates {n} --track-seed {seed}" in text.splitlines()[0]
    assert f"held out, under each fold's own choice: coverage {held['coverage']:.3f}" in text
    assert main(["evaluate", "--config", str(out), "--split", "all", "--track", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["recordings"]
    for rec, want in zip(recs, metrics[pick], strict=True):
        (row,) = [g for g in got if g["id"] == rec.id]
        assert row["track"]["coverage"] == pytest.approx(want["coverage"], abs=1e-9)
        assert row["track"]["false_track_frac"] == pytest.approx(want["false_track_frac"], abs=1e-9)


def test_compare_draws_the_tracker_candidates_from_the_given_space(monkeypatch):
    """compare's per-fold tracker search scores exactly the candidates of its
    track_space (configs/track_space_consistent.toml: births after two or more
    measurements), the given options first, and each fold picks one of them."""
    from torchdoa import Params, load_dataset
    from torchdoa.dataset import example_path
    from torchdoa.experiments import compare
    from torchdoa.tuning.track import load_track_space, sample_candidates

    space = load_track_space(Path(__file__).parents[1] / "configs" / "track_space_consistent.toml")
    assert space.birth_counts == (2, 3, 4) and "weight_power" in space.ranges
    seen = []
    scored = compare.candidates_on_frames

    def spy(candidates, *rest):
        seen.append(list(candidates))
        return scored(candidates, *rest)

    monkeypatch.setattr(compare, "candidates_on_frames", spy)
    ds = load_dataset(example_path())
    base = Params(ear_distance_m=ds.ear_distance_m, step=0.5, timing="scot", frame_s=0.2)
    n = 6
    (row,) = compare.compare_weightings(ds.recordings, base, ["scot"], [0.2], track=True,
                                        track_candidates=n, track_seed=5, track_space=space)
    want = sample_candidates(space, n, base.replace(timing="scot", frame_s=0.2), 5)
    assert len(seen) == len(ds.recordings) and all(c == want for c in seen)
    assert all(c.track_birth_count in (2, 3, 4) for c in want[1:])
    assert len({c.track_birth_count for c in want[1:]}) > 1
    for rec in ds.recordings:
        chosen = row.track_options_by_recording[rec.id]
        assert any(all(getattr(c, k) == v for k, v in chosen.items()) for c in want)


def test_the_weight_power_is_the_weight_read_as_one_minus_confidence_to_the_minus_power():
    """track_weight_power P: a run over weights w equals the run with P = 1 over
    1 - (1 - w)^P (the confidence c's 1 - c^-P), and with P = 1 the tracker is as before
    the option existed (the batched defaults)."""
    truth = torch.cat([torch.full((40,), 30.0), torch.full((40,), -50.0)]).double()
    t, az, _, ok, yaw = sparse_stream(truth, 2, 3.0)
    confidence = 1.0 + 0.1 * torch.rand(t.numel(), generator=torch.Generator().manual_seed(1),
                                        dtype=torch.float64)
    w = 1.0 - 1.0 / confidence
    for power in (4.0, 12.0):
        got = run_tracker(t, az, w, ok, yaw, weight_power=power, min_weight=0.2)
        want = run_tracker(t, az, 1.0 - (1.0 - w) ** power, ok, yaw, min_weight=0.2)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12, equal_nan=True)
    # with weights under min_weight no track is born; the power lifts them over it
    assert not run_tracker(t, az, w, ok, yaw, min_weight=0.2)[:, 4].any()
    assert run_tracker(t, az, w, ok, yaw, weight_power=12.0, min_weight=0.2)[:, 4].any()


def test_the_tracker_spaces_of_configs_load_and_draw_inside_their_ranges():
    """Every configs/track_space*.toml loads (a misspelt option is refused by
    TrackSpace.from_dict), and the candidates it draws keep the base options it leaves
    out and stay inside the ranges the file writes; those without a framing pass
    compare's check of a tracker-only space."""
    from torchdoa.experiments.compare import check_tracker_space
    from torchdoa.io.config import Params
    from torchdoa.tuning.track import load_track_space, sample_candidates

    base = Params(track_hold_s=4.0, track_walk_deg_s=12.0, track_still_walk_deg_s=3.0)
    paths = sorted((Path(__file__).parents[1] / "configs").glob("track_space*.toml"))
    assert any(p.name == "track_space_hold.toml" for p in paths)
    for path in paths:
        with open(path, "rb") as f:
            table = tomllib.load(f)["track"]
        space = load_track_space(path)
        drawn = sample_candidates(space, 17, base)
        assert drawn[0] == base
        for cand in drawn[1:]:
            for key in ("hold_s", "walk_deg_s", "still_walk_deg_s"):
                value = getattr(cand, "track_" + key)
                if key in table:
                    assert table[key][0] <= value <= table[key][1], (path.name, key)
                else:
                    assert value == getattr(base, "track_" + key), (path.name, key)
            assert cand.track_birth_count in table.get("birth_count", [base.track_birth_count])
        if "frame_s" not in table and "low" not in table and "voice" not in table:
            check_tracker_space(space)
        else:
            with pytest.raises(ValueError, match="tracker's options alone"):
                check_tracker_space(space)
