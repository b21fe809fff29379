import json
import shutil

import numpy as np
import pytest
import soundfile as sf
import torch

from torchdoa.dataset import (
    Dataset,
    DatasetError,
    Labels,
    Recording,
    example_path,
    load_dataset,
    read_labels,
    write_dataset,
)


def make_dataset(root, n=2, rate=16000, seconds=1.0):
    rng = np.random.default_rng(0)
    recs = []
    for i in range(n):
        audio = torch.from_numpy(rng.uniform(-0.5, 0.5, (2, int(rate * seconds))).astype("float32"))
        recs.append(Recording(f"r{i}", audio, rate, Labels.from_rows([[0.1, 0.5, 10, 20]]),
                              "train", 1 + i, "synthetic"))
    write_dataset(Dataset("tiny", rate, recs, 0.18), root)
    return root


def test_round_trip(tmp_path):
    make_dataset(tmp_path)
    ds = load_dataset(tmp_path)
    assert [r.id for r in ds.recordings] == ["r0", "r1"]
    assert ds.recordings[1].weight == 2
    assert ds.ear_distance_m == 0.18
    assert ds.recordings[0].audio.shape == (2, 16000)
    assert ds.recordings[0].labels.rows() == [[0.1, 0.5, 10.0, 20.0]]


def test_example_dataset_ships():
    ds = load_dataset(example_path())
    assert len(ds.recordings) >= 2
    size = sum(p.stat().st_size for p in example_path().iterdir())
    assert size < 5e6


def _edit_manifest(root, fn):
    path = root / "dataset.json"
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(format="other/2"), "unknown format"),
    (lambda m: m["recordings"][1].update(weight=0), "r1.*weight must be positive"),
    (lambda m: m["recordings"][1].update(weight=-2), "weight must be positive"),
    (lambda m: m["recordings"][0].update(audio="missing.flac"), "missing.flac: audio file not found"),
    (lambda m: m["recordings"][0].update(labels="nope.csv"), "nope.csv: label file not found"),
    (lambda m: m.update(sample_rate=8000), "r0.flac: sample rate 16000 Hz differs"),
    (lambda m: m["recordings"][0].update(split="dev"), "split must be train or test"),
])
def test_manifest_errors(tmp_path, edit, message):
    make_dataset(tmp_path)
    _edit_manifest(tmp_path, edit)
    with pytest.raises(DatasetError, match=message):
        load_dataset(tmp_path)


def test_channel_count_errors(tmp_path):
    make_dataset(tmp_path)
    sf.write(tmp_path / "r1.flac", np.zeros((1600, 1)), 16000)
    with pytest.raises(DatasetError, match="r1.flac: expected 2 channels.*got 1"):
        load_dataset(tmp_path)
    sf.write(tmp_path / "r1.flac", np.zeros((1600, 3)), 16000)
    with pytest.raises(DatasetError, match="r1.flac: expected 2 channels.*got 3"):
        load_dataset(tmp_path)


def test_unreadable_and_nan_audio(tmp_path):
    make_dataset(tmp_path)
    (tmp_path / "r0.flac").write_bytes(b"not audio at all")
    with pytest.raises(DatasetError, match="r0.flac: unreadable audio"):
        load_dataset(tmp_path)
    make_dataset(tmp_path)
    bad = np.zeros((1600, 2), dtype="float32")
    bad[10, 1] = np.nan
    sf.write(tmp_path / "r0.wav", bad, 16000, subtype="FLOAT")
    _edit_manifest(tmp_path, lambda m: m["recordings"][0].update(audio="r0.wav"))
    with pytest.raises(DatasetError, match="r0.wav: audio holds NaN"):
        load_dataset(tmp_path)


def test_resample(tmp_path):
    make_dataset(tmp_path)
    for name in ("r0.flac", "r1.flac"):
        data, _ = sf.read(tmp_path / name)
        sf.write(tmp_path / name, data, 48000)  # the same samples, labelled 48 kHz
    _edit_manifest(tmp_path, lambda m: m.update(sample_rate=48000))
    ds = load_dataset(tmp_path, resample_to=16000)
    assert ds.sample_rate == 16000
    assert abs(ds.recordings[0].audio.shape[1] - 16000 / 3) <= 1


@pytest.mark.parametrize("text, message", [
    ("start,end,a,b\n0,1,0,0\n", "label header must be"),
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n1.0,0.5,0,0\n", "row 2: end_s 0.5 <= start_s"),
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n1.0,1.0,0,0\n", "row 2: end_s 1.0 <= start_s"),
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n0,1,0,0\n0.5,2,0,0\n", "row 3: row overlaps"),
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n3,4,0,0\n1,2,0,0\n", "row 3: rows are not sorted"),
    # the full circle is [-180, 180): +180 is written -180
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n0,1,180,0\n", "row 2: azimuth 180.0 outside"),
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n0,1,0,-180.5\n", "azimuth -180.5 outside"),
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n0,x,0,0\n", "row 2: not a number"),
    ("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n0,1,0\n", "row 2: expected 4 values"),
])
def test_label_errors(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message) as info:
        read_labels(path)
    assert "bad.csv" in str(info.value)


def test_bad_labels_load_nothing(tmp_path):
    make_dataset(tmp_path)
    (tmp_path / "r1.csv").write_text("start_s,end_s,azimuth_start_deg,azimuth_end_deg\n2,1,0,0\n")
    with pytest.raises(DatasetError, match="r1.csv, row 2"):
        load_dataset(tmp_path)


def test_copy_of_example(tmp_path):
    shutil.copytree(example_path(), tmp_path / "ex")
    assert load_dataset(tmp_path / "ex" / "dataset.json").name == "torchdoa-example"


def test_full_circle_labels_and_yaw_round_trip(tmp_path):
    """The format's extension: a talker behind the head on the left (+135 deg), and a
    head turning 30 deg left between 1 s and 2 s, written and read back."""
    from torchdoa.io.dataset import YawTrack, read_yaw

    audio = torch.zeros(2, 48000)
    yaw = YawTrack(torch.tensor([1.0, 2.0], dtype=torch.float64),
                   torch.tensor([0.0, 30.0], dtype=torch.float64))
    rec = Recording("r0", audio, 16000, Labels.from_rows([[0.2, 2.8, 135.0, 105.0]]), yaw=yaw)
    write_dataset(Dataset("circle", 16000, [rec]), tmp_path)
    assert (tmp_path / "r0.yaw.csv").read_text().splitlines()[0] == "time_s,yaw_deg"
    got = load_dataset(tmp_path).recordings[0]
    assert got.labels.rows() == [[0.2, 2.8, 135.0, 105.0]]
    # linear between knots, constant outside them
    t = torch.tensor([0.0, 1.0, 1.5, 2.0, 3.0])
    assert got.yaw.at(t).tolist() == [0.0, 0.0, 15.0, 30.0, 30.0]
    speech, truth = got.labels.frames(torch.tensor([0.1, 0.2, 1.5, 2.8], dtype=torch.float64))
    assert speech.tolist() == [False, True, True, False]
    assert torch.rad2deg(truth[2]).item() == pytest.approx(135.0 - 30.0 * 1.3 / 2.6)
    (tmp_path / "bad.yaw.csv").write_text("time,yaw\n0,1\n")
    with pytest.raises(DatasetError, match="yaw header must be time_s,yaw_deg"):
        read_yaw(tmp_path / "bad.yaw.csv")
    (tmp_path / "bad.yaw.csv").write_text("time_s,yaw_deg\n1,0\n1,5\n")
    with pytest.raises(DatasetError, match="not after the previous knot"):
        read_yaw(tmp_path / "bad.yaw.csv")


def test_motion_track_round_trip_and_checks(tmp_path):
    """``REC.motion.csv``: the motors' activity, written, read back and checked."""
    from torchdoa.io.dataset import MotionTrack, read_motion

    motion = MotionTrack(torch.tensor([0.0, 1.0, 1.2, 2.0], dtype=torch.float64),
                         torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=torch.float64))
    rec = Recording("r0", torch.zeros(2, 48000), 16000, Labels.from_rows([[0.2, 2.8, 10.0, 10.0]]),
                    motion=motion)
    write_dataset(Dataset("robot", 16000, [rec]), tmp_path)
    assert (tmp_path / "r0.motion.csv").read_text().splitlines()[:3] == ["time_s,activity", "0,0", "1,0"]
    got = load_dataset(tmp_path).recordings[0]
    assert got.yaw is None
    assert got.motion.at(torch.tensor([0.5, 1.1, 1.5, 9.0])).tolist() == pytest.approx([0, 0.5, 1, 1])
    (tmp_path / "bad.motion.csv").write_text("time_s,activity\n0,0\n1,1.5\n")
    with pytest.raises(DatasetError, match=r"activity outside \[0, 1\]"):
        read_motion(tmp_path / "bad.motion.csv")
