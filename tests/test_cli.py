import csv
import json
import subprocess
import sys

import pytest
from conftest import CONFIGS, KEMAR

from torchdoa.cli import main
from torchdoa.config import load_params
from torchdoa.dataset import example_path


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "torchdoa", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_evaluate_json_on_example():
    out = run_cli("evaluate", "--json", "--config", CONFIGS / "paper_best.toml")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)  # exactly one JSON object
    assert set(data) == {"recordings", "objectives"}
    assert set(data["objectives"]) == {"classification", "doa", "joint", "joint_reg"}
    keys = {"id", "f1", "precision", "recall", "mse", "mae_deg", "n_frames", "n_speech", "n_good",
            "n_confused"}
    assert all(set(r) == keys for r in data["recordings"])
    assert len(data["recordings"]) == 3
    # a bar over the recordings on standard error, none with --no-progress, the same JSON
    assert "evaluate" in out.stderr and "3/3" in out.stderr
    quiet = run_cli("evaluate", "--json", "--no-progress", "--config", CONFIGS / "paper_best.toml")
    assert quiet.returncode == 0 and "3/3" not in quiet.stderr and "recording/s" not in quiet.stderr
    assert json.loads(quiet.stdout) == data


def test_evaluate_failed_trial_is_inf_string():
    out = run_cli("evaluate", "--json", "--low", "1000", "--high", "2000")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["objectives"]["joint"] == "inf"
    assert data["recordings"][0]["mse"] == "inf"


def test_flags_override_config(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    assert main(["calibrate", "--write-config", str(cfg), "--frame", "0.3"]) == 0
    p = load_params(cfg)
    assert p.frame_s == 0.3 and 0.15 < p.ear_distance_m < 0.22
    assert "ear distance D =" in capsys.readouterr().out


def test_estimate_csv_and_plot(tmp_path):
    rec = example_path() / "r01.flac"
    out = run_cli("estimate", rec, "--labels", example_path() / "r01.csv", "--out",
                  tmp_path / "t.csv", "--plot", tmp_path / "t.png", "--timing", "scot")
    assert out.returncode == 0, out.stderr
    rows = list(csv.reader(open(tmp_path / "t.csv")))
    assert rows[0] == ["time_s", "itd_s", "azimuth_deg", "ratio", "good", "confidence"]
    assert len(rows) > 10 and {r[4] for r in rows[1:]} <= {"0", "1"}
    assert (tmp_path / "t.png").stat().st_size > 10000
    assert "f1" in out.stderr


def test_clear_errors():
    out = run_cli("evaluate", "/nonexistent/folder")
    assert out.returncode == 2 and "dataset manifest not found" in out.stderr
    out = run_cli("evaluate", "--low", "5", "--high", "2")
    assert out.returncode == 2 and "must be below high" in out.stderr
    out = run_cli("estimate", "missing.wav")
    assert out.returncode == 2 and "missing.wav: audio file not found" in out.stderr


def test_evaluate_kemar_split(kemar):
    out = run_cli("evaluate", KEMAR, "--split", "train", "--json", "--calibrate")
    assert out.returncode == 0, out.stderr
    assert len(json.loads(out.stdout)["recordings"]) == 8
    with pytest.raises(SystemExit):
        main(["evaluate", str(KEMAR), "--split", "dev"])


def test_version_and_examples_in_help(capsys):
    from torchdoa import __version__

    out = run_cli("--version")  # the installed entry point, in a process of its own
    assert out.returncode == 0 and out.stdout.strip() == f"torchdoa {__version__}"
    top = run_cli("--help").stdout
    assert "``" not in top and "example:  torchdoa evaluate" in top
    # Each command's help in this process: argparse prints it and exits 0.
    for cmd in ("estimate", "evaluate", "calibrate", "optimize", "train-selector",
                "train-weighting", "compare", "confidence", "export", "listen", "latency",
                "simulate"):
        with pytest.raises(SystemExit) as stop:
            main([cmd, "--help"])
        assert stop.value.code == 0, cmd
        text = capsys.readouterr().out
        assert text.rstrip().splitlines()[-1].startswith(f"example:  torchdoa {cmd}"), cmd


def test_calibrate_json_on_example():
    out = run_cli("calibrate", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert 0.1 < data["ear_distance_m"] < 0.3 and data["n_frames"] > 0


def _evaluate_json(capsys, *args):
    assert main(["evaluate", "--json", *map(str, args)]) == 0
    return json.loads(capsys.readouterr().out)


def test_evaluate_against_a_baseline_gives_each_recordings_mae_difference(capsys, tmp_path):
    """`evaluate --baseline`: the baseline's rows equal its own evaluation, each
    recording's difference equals the two MAEs' and lies in its interval, and a
    configuration against itself differs by exactly 0."""
    scot = tmp_path / "scot.toml"
    scot.write_text((CONFIGS / "paper_best.toml").read_text().replace('timing = "phat"', 'timing = "scot"'))
    ours = _evaluate_json(capsys, "--config", CONFIGS / "paper_best.toml")
    theirs = _evaluate_json(capsys, "--config", scot)
    both = _evaluate_json(capsys, "--config", CONFIGS / "paper_best.toml", "--baseline", scot)
    assert both["recordings"] == ours["recordings"]
    assert both["baseline"]["recordings"] == theirs["recordings"]
    assert both["baseline"]["params"]["timing"] == "scot"
    diffs = both["baseline"]["mae_difference_by_recording"]
    assert any(abs(d) > 0.05 for d, _, _ in diffs.values())  # the two timings do differ
    for a, b in zip(ours["recordings"], theirs["recordings"], strict=True):
        d, lo, hi = diffs[a["id"]]
        assert d == pytest.approx(a["mae_deg"] - b["mae_deg"], abs=1e-6)
        assert lo <= d <= hi and lo < hi
    same = _evaluate_json(capsys, "--config", scot, "--baseline", scot)
    assert all(v == [0.0, 0.0, 0.0] for v in same["baseline"]["mae_difference_by_recording"].values())
    assert main(["evaluate", "--config", str(CONFIGS / "paper_best.toml"), "--baseline", str(scot),
                 "--plot-dir", str(tmp_path / "plots")]) == 0
    text = capsys.readouterr().out
    assert "against the baseline" in text and all(r["id"] in text for r in ours["recordings"])
    assert (tmp_path / "plots" / "baseline.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A bad baseline file fails before any evaluation, naming the file.
    bad = tmp_path / "bad.toml"
    bad.write_text('[params]\ntimingg = "phat"\n')
    assert main(["evaluate", "--baseline", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "timingg" in err


def test_a_config_leaves_out_the_ear_distance_only_where_it_came_from_the_dataset(tmp_path):
    """``ear_distance_from_dataset``: true only when neither the config file nor
    ``--ear-distance`` gives one and the dataset has one; ``save_params(omit=...)``
    leaves the field out and ``load_params`` reads the default back, or the distance
    it is given for a file without one."""
    import argparse

    from torchdoa.apps.cli.parser import ear_distance_from_dataset
    from torchdoa.io.config import Params, load_params, save_params
    from torchdoa.io.dataset import example_path, load_dataset

    ds = load_dataset(example_path())
    assert ds.ear_distance_m
    with_d, without_d = tmp_path / "with.toml", tmp_path / "without.toml"
    save_params(Params(ear_distance_m=0.2), with_d)
    save_params(Params(ear_distance_m=0.2), without_d, omit=("ear_distance_m",))
    assert "ear_distance_m" in with_d.read_text() and "ear_distance_m" not in without_d.read_text()
    assert load_params(without_d).ear_distance_m == Params().ear_distance_m
    # the fallback fills only the distance a file leaves out
    assert load_params(without_d, 0.17).ear_distance_m == 0.17
    assert load_params(with_d, 0.17).ear_distance_m == 0.2

    def args(config=None, d=None):
        return argparse.Namespace(config=config, ear_distance_m=d)

    assert ear_distance_from_dataset(args(), ds)
    assert ear_distance_from_dataset(args(without_d), ds)
    assert not ear_distance_from_dataset(args(with_d), ds)
    assert not ear_distance_from_dataset(args(None, 0.16), ds)
    assert not ear_distance_from_dataset(args(), None)
