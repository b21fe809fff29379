"""Onset-to-DOA latency (the paper's Fig. 18) on hand-made rows and through the CLI."""
import json
import math

import numpy as np
import pytest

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


def test_held_out_thresholds_never_see_their_recordings_labels():
    import dataclasses

    import torch

    from torchdoa.compare import fit_thresholds, held_out_thresholds
    from torchdoa.config import Params
    from torchdoa.metrics import label_frames
    from torchdoa.pipeline import Pipeline

    recs = load_dataset(example_path()).split("train")
    params = Params(frame_s=0.35)
    fits = held_out_thresholds(recs, params)
    assert len(fits) == len(recs)
    # Fold 0 by hand: the fit over the other recordings' frames.
    pipe = Pipeline(params, 16000)
    ratios, speech, sq = [], [], []
    for rec in recs[1:]:
        t = pipe.estimate(rec.audio)
        s, truth = label_frames(t.times, rec.labels.start_s, rec.labels.end_s,
                                rec.labels.azimuth_start_deg, rec.labels.azimuth_end_deg)
        ratios.append(t.ratio.double())
        speech.append(s)
        sq.append((t.azimuth.double() - truth).square())
    w = torch.tensor([r.weight for r in recs[1:]], dtype=torch.float64)
    assert fits[0] == fit_thresholds(ratios, speech, sq, w, 0.35, "joint")
    # Recording 0's labels moved 40 deg: its own fold is unchanged, another's moves.
    lab = recs[0].labels
    moved = dataclasses.replace(lab, azimuth_start_deg=lab.azimuth_start_deg + 40,
                                azimuth_end_deg=lab.azimuth_end_deg + 40)
    refit = held_out_thresholds([dataclasses.replace(recs[0], labels=moved)] + recs[1:], params)
    assert refit[0] == fits[0]
    assert refit[1:] != fits[1:]


def test_latency_held_out_streams_each_recording_with_its_fold(capsys):
    from torchdoa.config import Params
    from torchdoa.latency import stream_recording
    from torchdoa.streaming import StreamingDOA, script

    assert main(["latency", "--frames", "0.35", "--held-out", "--json"]) == 0
    (r,) = json.loads(capsys.readouterr().out)["rows"]
    recs = load_dataset(example_path()).split("train")
    assert len(r["thresholds"]) == len(recs)
    lat = []
    for rec, (low, high) in zip(recs, r["thresholds"], strict=True):
        p = Params(frame_s=0.35, low=low, high=high,
                   ear_distance_m=load_dataset(example_path()).ear_distance_m)
        run = stream_recording(script(StreamingDOA(p, 16000)), rec.audio, 16000)
        lat.append(onset_latencies(run, rec.labels, 0.35))
    lat = np.concatenate(lat)
    found = lat[~np.isnan(lat)]
    assert r["n_detected"] == found.size
    # Availability includes each chunk's measured compute time (microseconds).
    assert r["mean_s"] == pytest.approx(found.mean(), abs=2e-3)
