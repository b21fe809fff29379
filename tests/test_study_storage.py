"""TPE studies on a real database: two workers on one PostgreSQL study, one killed
with ``kill -9`` mid-run, and the study resumed. The test starts a throwaway cluster
from the Debian ``postgresql`` package (``.ci/run`` installs it)."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import sqlalchemy

from torchdoa.io.dataset import example_path
from torchdoa.tuning.storage import local_postgres

SPACE = """[grid]
voice = ["srmr", "po"]
timing = ["phat", "scot"]
frame_s = {min = 0.2, max = 0.4, step = 0.1}
step = {min = 0.5, max = 1.0, step = 0.5}
"""


@pytest.fixture(scope="module")
def postgres():
    """A throwaway PostgreSQL cluster and its optuna URL."""
    pytest.importorskip("psycopg")
    try:
        with local_postgres() as url:
            yield url
    except FileNotFoundError as exc:
        pytest.skip(f"{exc} (.ci/run installs it)")


def _worker(url, space, trials, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "torchdoa", "optimize", str(example_path()), "--method", "tpe",
         "--space", str(space), "--objective", "joint", "--storage", url, "--study", "shared",
         "--trials", str(trials), "--heartbeat", "1", "--json", "--no-progress", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_killed_worker_loses_no_trial_and_its_running_ones_fail(postgres, tmp_path):
    import optuna
    from optuna.trial import TrialState

    space = tmp_path / "space.toml"
    space.write_text(SPACE)
    # Created once before the workers start (two creating it at once can race).
    optuna.create_study(study_name="shared", storage=postgres, direction="minimize")

    def trials():
        return optuna.load_study(study_name="shared", storage=postgres).get_trials(deepcopy=False)

    doomed = _worker(postgres, space, 5000, "--batch", "4")
    survivor = _worker(postgres, space, 12)
    engine = sqlalchemy.create_engine(postgres)

    def beating():
        """Running trials with a heartbeat: optuna never fails one without (the instant
        between a trial's creation and its first beat, which tpe_search keeps short)."""
        with engine.connect() as conn:
            return {n for (n,) in conn.execute(sqlalchemy.text(
                "SELECT t.number FROM trials t JOIN trial_heartbeats h "
                "ON h.trial_id = t.trial_id WHERE t.state = 'RUNNING'"))}

    # Both work on the study until the survivor's 12 trials are done; then every running
    # trial is the doomed worker's, and it is killed holding one.
    out, err = survivor.communicate(timeout=300)
    assert survivor.returncode == 0, err
    deadline = time.time() + 120
    while True:
        assert time.time() < deadline and doomed.poll() is None, doomed.communicate()[1][-2000:]
        os.kill(doomed.pid, signal.SIGSTOP)  # frozen, so what it holds cannot change
        orphans = beating()
        if orphans:
            break
        os.kill(doomed.pid, signal.SIGCONT)
        time.sleep(0.02)
    os.kill(doomed.pid, signal.SIGKILL)
    doomed.wait()
    before = {t.number: t.value for t in trials() if t.state == TrialState.COMPLETE}
    assert len(before) >= 12
    time.sleep(3.5)  # past the grace period of three missed 1 s heartbeats
    resumed = _worker(postgres, space, 4)
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    final = {t.number: t for t in trials()}
    assert all(final[n].state == TrialState.FAIL for n in orphans)
    assert not beating()  # no trial with a heartbeat is left RUNNING
    # No finished trial lost: every one completed before the kill is there, unchanged.
    assert all(final[n].state == TrialState.COMPLETE and final[n].value == v
               for n, v in before.items())
    complete = [t for t in final.values() if t.state == TrialState.COMPLETE]
    assert len(complete) >= len(before) + 4  # the resumed run's trials were added
    study = optuna.load_study(study_name="shared", storage=postgres)
    assert study.best_value == min(t.value for t in complete)
    best = json.loads(out)["best"]
    assert best["objective"] == pytest.approx(study.best_value, rel=1e-4)


def test_until_counts_the_studys_completed_trials(postgres, tmp_path):
    import optuna
    from optuna.trial import TrialState

    space = tmp_path / "space.toml"
    space.write_text(SPACE)
    optuna.create_study(study_name="until", storage=postgres, direction="minimize")
    for _ in range(2):  # the second run finds 10 completed and adds none
        p = subprocess.run([sys.executable, "-m", "torchdoa", "optimize", str(example_path()),
                            "--method", "tpe", "--space", str(space), "--storage", postgres,
                            "--study", "until", "--until", "10", "--json", "--no-progress"],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        done = optuna.load_study(study_name="until", storage=postgres).get_trials(
            states=(TrialState.COMPLETE,))
        assert len(done) == 10  # one worker asks no more than the study lacks
