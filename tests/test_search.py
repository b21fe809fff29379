import signal
import subprocess
import sys
import time

import optuna
import pytest
import torch
from conftest import assert_grid_equals_pipeline, assert_trials_equal_pipeline

from torchdoa.config import Params, SearchSpace
from torchdoa.core.frame_model import FrameModel
from torchdoa.dataset import example_path, load_dataset
from torchdoa.framing import FrameGeometry, frame_signal, history_frames
from torchdoa.search import (
    lattice_cache,
    lattice_take,
    open_storage,
    threshold_pairs,
    tpe_search,
)
from torchdoa.voice import mono_mix


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_grid_equals_single_evaluation_every_combination(example):
    space = SearchSpace(voice=("srmr", "po"), timing=("xcorr", "phat", "scot"),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(1.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    n_finite = assert_grid_equals_pipeline(example.split("train"), space,
                                           Params(ear_distance_m=example.ear_distance_m),
                                           "joint_reg")
    assert n_finite > 50


def test_grid_with_the_new_selectors_equals_single_evaluation(example):
    space = SearchSpace(voice=("srmr_causal", "learned", "silero"), timing=("phat",),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(0.2, 1.4, 0.6), high=(0.8, 2.0, 0.6))
    base = Params(ear_distance_m=example.ear_distance_m, history_s=0.45)
    n_finite = assert_grid_equals_pipeline(example.split("train"), space, base, rel=1e-6)
    assert n_finite > 20


def test_lattice_take_equals_each_steps_own_frames(example):
    """Steps filled one after another from one lattice cache (every 2nd, 3rd, then
    every frame) give the features of each step's own frames computed afresh."""
    rec = example.recordings[0]
    audio = rec.audio.double()
    L, g, K = 1600, 400, 10
    timings, voices = ["xcorr", "scot"], ["srmr", "po", "srmr_causal"]
    model = FrameModel(FrameGeometry(rec.sample_rate, L, g, K, 8000), timings, voices,
                       Params(), dtype=torch.float64)
    cache = lattice_cache(rec, audio, L, g)
    n = cache.frames.size(0)
    for m in (2, 3, 1):
        idx = torch.arange(0, n, m)
        tau, rows = lattice_take(cache, idx, model, timings, voices, chunk=37)
        own = frame_signal(audio, L, g * m)
        hist = history_frames(mono_mix(audio), L, g * m, 8000)
        ref_tau, ref_rows, _ = model.features(own, hist)
        assert tau.shape == ref_tau.shape == (2, own.size(0))
        torch.testing.assert_close(tau, ref_tau, rtol=0, atol=1e-12)
        for got, ref in zip(rows, ref_rows, strict=True):
            torch.testing.assert_close(got, ref, rtol=1e-9, atol=0)
    assert all(bool(d.all()) for d in cache.done.values())


def test_threshold_pairs_count():
    assert len(threshold_pairs(SearchSpace())) == 7545
    assert SearchSpace().n_combinations() == 16_342_470


@pytest.mark.parametrize("voices,timings,n_trials", [
    (("srmr", "po"), ("xcorr", "phat", "scot"), 16),
    # the causal selectors read the lattice cache's history windows and raw features
    (("srmr_causal", "learned"), ("phat",), 24),
])
def test_tpe_on_grid_values_are_the_pipeline_values(example, tmp_path, voices, timings,
                                                    n_trials):
    recs = example.split("train")
    space = SearchSpace(voice=voices, timing=timings,
                        frame_s=(0.2, 0.4, 0.1), step=(0.5, 1.0, 0.25))
    base = Params(ear_distance_m=example.ear_distance_m)
    res = tpe_search(recs, "joint", space, base, n_trials=n_trials, seed=1,
                     storage=str(tmp_path / "g.journal"), progress=False)
    assert res.n_evaluated == n_trials
    for t in res.trials:
        assert round(t.params["frame_s"], 10) in (0.2, 0.3, 0.4)
    n_finite = assert_trials_equal_pipeline(recs, res.trials, base)
    assert n_finite >= 5


def test_tpe_reproducible(example, tmp_path):
    recs = example.split("train")[:1]
    a = tpe_search(recs, "joint", n_trials=6, seed=3, storage=str(tmp_path / "a.journal"),
                   progress=False)
    b = tpe_search(recs, "joint", n_trials=6, seed=3, storage=str(tmp_path / "b.journal"),
                   progress=False)
    assert [t.params for t in a.trials] == [t.params for t in b.trials]
    assert [t.value for t in a.trials] == [t.value for t in b.trials]


def _finished(path, name="s"):
    study = optuna.load_study(study_name=name, storage=open_storage(str(path), name))
    return [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]


def _optimize(path, trials, seed=0):
    return subprocess.Popen([sys.executable, "-m", "torchdoa", "optimize", "--method", "tpe",
                             "--trials", str(trials), "--storage", str(path), "--study", "s",
                             "--objective", "joint", "--seed", str(seed), "--batch", "1",
                             "--no-progress", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_kill_and_resume(tmp_path):
    path = tmp_path / "study.journal"
    proc = _optimize(path, 500)
    deadline = time.time() + 120
    while time.time() < deadline:
        time.sleep(0.5)
        if path.exists() and len(_finished(path)) >= 3:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = {t.number: t.value for t in _finished(path)}
    assert len(before) >= 3
    again = _optimize(path, 2)
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    after = {t.number: t.value for t in _finished(path)}
    assert all(after[k] == v for k, v in before.items())  # nothing finished was lost
    assert len(after) == len(before) + 2


def test_two_workers_share_a_study(tmp_path):
    path = tmp_path / "shared.journal"
    optuna.create_study(study_name="s", storage=open_storage(str(path), "s"))
    procs = [_optimize(path, 4, seed=s) for s in (1, 2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    assert len(_finished(path)) == 8


def test_default_study_is_per_problem(example, tmp_path):
    """One journal, two searches of other recordings: neither sees the other's trials
    (a best trial of another dataset would be meaningless), and the same search again
    resumes its own study."""
    from torchdoa.tuning.tpe import study_name_for

    path = str(tmp_path / "shared.journal")
    recs = example.split("train")
    a = tpe_search(recs[:1], "joint", n_trials=4, seed=0, storage=path, progress=False)
    b = tpe_search(recs[1:2], "joint", n_trials=3, seed=0, storage=path, progress=False)
    assert len(a.trials) == 4 and len(b.trials) == 3
    again = tpe_search(recs[:1], "joint", n_trials=2, seed=0, storage=path, progress=False)
    assert len(again.trials) == 6
    name = study_name_for(recs[:1], "joint", SearchSpace(), Params(), 0.5, None, 0.0, True)
    assert name != study_name_for(recs[1:2], "joint", SearchSpace(), Params(), 0.5, None, 0.0, True)
    assert name != study_name_for(recs[:1], "doa", SearchSpace(), Params(), 0.5, None, 0.0, True)
    assert {s.study_name for s in optuna.get_all_study_summaries(open_storage(path, "x"))} == {
        name, study_name_for(recs[1:2], "joint", SearchSpace(), Params(), 0.5, None, 0.0, True)}
    # The cross-validated threshold rule names its own study where it is set, and leaves
    # the names of the studies before it as they were.
    folds = [[0]]
    plain = study_name_for(recs[:1], "joint", SearchSpace(), Params(), 0.5, folds, 0.0, True)
    assert plain == study_name_for(recs[:1], "joint", SearchSpace(), Params(), 0.5, folds, 0.0,
                                   True, 0.0, 0)
    assert len({plain, study_name_for(recs[:1], "joint", SearchSpace(), Params(), 0.5, folds, 0.0,
                                      True, 0.7, 0),
                study_name_for(recs[:1], "joint", SearchSpace(), Params(), 0.5, folds, 0.0,
                               True, 0.0, 2)}) == 3
