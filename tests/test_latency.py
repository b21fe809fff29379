"""Onset-to-DOA latency (the paper's Fig. 18) on hand-made rows and through the CLI."""
import json
import math

import numpy as np

from torchdoa.cli import main
from torchdoa.dataset import Labels, example_path, load_dataset
from torchdoa.latency import StreamRun, onset_latencies


def row(t, az_deg, good):
    return [t, 0.0, math.radians(az_deg), 2.0, float(good)]


def test_onset_latencies_by_hand():
    labels = Labels.from_rows([[1.0, 2.0, 30.0, 30.0], [3.0, 4.0, -40.0, -20.0],
                               [5.0, 5.5, 0.0, 0.0]])
    frames = [  # (centre, azimuth, good, available)
        (0.7, 30.0, True, 0.95),    # before the first onset: not a response to it
        (0.9, 30.0, True, 1.05),    # first onset: 0.05 s
        (2.9, -40.0, True, 2.99),   # before the second onset
        (3.0, 10.0, True, 3.10),    # 45 deg off the truth (-40 + ...): ignored
        (3.1, -38.0, False, 3.30),  # not good: ignored
        (3.25, -31.0, True, 3.40),  # truth at 3.25 s is -35 deg: 0.40 s
        (4.9, 0.0, False, 5.20),    # third onset: no good frame before its turn ends
        (5.9, 0.0, True, 5.95),     # after the turn (5.5 s) plus one frame (0.35 s)
    ]
    run = StreamRun(np.array([row(t, a, g) for t, a, g, _ in frames]),
                    np.array([f[3] for f in frames]), np.zeros(10))
    lat = onset_latencies(run, labels, frame_s=0.35, tolerance_deg=20)
    np.testing.assert_allclose(lat[:2], [0.05, 0.40])
    assert np.isnan(lat[2])
    # A wider tolerance accepts the 45-deg error at 3.10 s.
    np.testing.assert_allclose(onset_latencies(run, labels, 0.35, 60)[1], 0.10)


def test_latency_cli_json(capsys):
    assert main(["latency", "--frames", "0.35", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    (r,) = data["rows"]
    n_rows = sum(len(rec.labels) for rec in load_dataset(example_path()).split("train"))
    assert r["frame_s"] == 0.35 and r["n_onsets"] == n_rows
    assert 0 < r["n_detected"] <= n_rows
    assert 0.0 < r["mean_s"] < 2.0
    assert 0 < r["compute_median_ms"] <= r["compute_p99_ms"]
