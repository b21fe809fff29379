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


def test_version_and_examples_in_help():
    from torchdoa import __version__

    out = run_cli("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"torchdoa {__version__}"
    top = run_cli("--help").stdout
    assert "``" not in top and "example:  torchdoa evaluate" in top
    for cmd in ("estimate", "evaluate", "calibrate", "optimize", "train-selector", "compare",
                "export", "listen", "latency"):
        text = run_cli(cmd, "--help").stdout
        assert text.rstrip().splitlines()[-1].startswith(f"example:  torchdoa {cmd}"), cmd


def test_calibrate_json_on_example():
    out = run_cli("calibrate", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert 0.1 < data["ear_distance_m"] < 0.3 and data["n_frames"] > 0
