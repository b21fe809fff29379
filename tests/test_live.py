"""`torchdoa listen`: file replay, device errors, and a real audio server (PulseAudio)."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from torchdoa.config import Params
from torchdoa.dataset import example_path, load_dataset
from torchdoa.live import check_input_device
from torchdoa.pipeline import Pipeline

ROOT = Path(__file__).resolve().parents[1]


def listen_cmd(*args):
    return [sys.executable, "-m", "torchdoa", "listen", *map(str, args)]


@pytest.fixture(scope="module")
def recording():
    return load_dataset(example_path()).recordings[0]


def jsonl(text):
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_file_replay_reports_the_offline_good_frames(recording):
    track = Pipeline(Params()).estimate(recording.audio)
    good = track.good.numpy()
    out = subprocess.run(listen_cmd("--file", example_path() / "r01.flac", "--jsonl"),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = jsonl(out.stdout)
    assert len(rows) == good.sum() > 10
    np.testing.assert_allclose([r["time_s"] for r in rows], track.times.numpy()[good], atol=1e-5)
    np.testing.assert_allclose([r["azimuth_deg"] for r in rows],
                               np.degrees(track.azimuth.numpy()[good]), atol=1e-3)
    assert "stopped after 24.02 s of audio" in out.stderr


def test_realtime_replay_keeps_pace():
    start = time.monotonic()
    out = subprocess.run(listen_cmd("--file", example_path() / "r01.flac", "--realtime",
                                    "--duration", "4", "--jsonl"),
                         capture_output=True, text=True, timeout=300)
    wall = time.monotonic() - start
    assert out.returncode == 0, out.stderr
    rows = jsonl(out.stdout)
    assert len(rows) >= 3
    # Frames arrive as fast as the audio would: wall-clock gaps follow the frame times.
    gaps = np.diff([r["unix_time"] for r in rows]) - np.diff([r["time_s"] for r in rows])
    assert np.abs(gaps).max() < 0.15
    assert wall >= 4.0


def test_device_with_one_channel_is_refused():
    check_input_device({"name": "stereo mic", "max_input_channels": 2}, "mic")
    with pytest.raises(ValueError, match="1 input channel.*needs 2"):
        check_input_device({"name": "mono mic", "max_input_channels": 1}, "mono")


def test_realtime_needs_a_file():
    out = subprocess.run(listen_cmd("--realtime"), capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--realtime replays a file" in out.stderr


def _portaudio_missing() -> str:
    try:
        import sounddevice  # noqa: F401
    except (ImportError, OSError) as exc:
        return f"sounddevice/PortAudio unavailable: {exc}"
    return ""


def test_missing_device_is_a_clear_error():
    why = _portaudio_missing()
    if why:
        pytest.skip(why)
    out = subprocess.run(listen_cmd("--device", "no-such-microphone"), capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2
    assert "no input device 'no-such-microphone'" in out.stderr


@pytest.fixture
def pulse(tmp_path):
    """A private PulseAudio daemon with a null sink (scripts/pulse_up.sh); its env."""
    missing = [b for b in ("pulseaudio", "pactl", "paplay") if shutil.which(b) is None]
    why = _portaudio_missing() or (f"PulseAudio tools missing: {missing}" if missing else "")
    if why:
        pytest.skip(why)
    keys = ("XDG_RUNTIME_DIR", "XDG_CONFIG_HOME", "XDG_STATE_HOME", "PULSE_SERVER", "PULSE_SINK",
            "PULSE_SOURCE", "PA_PID")
    script = f"source {ROOT / 'scripts' / 'pulse_up.sh'} >&2; " + "; ".join(
        f'echo "{k}=${k}"' for k in keys)
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    env = dict(line.split("=", 1) for line in out.stdout.splitlines() if "=" in line)
    yield {**os.environ, **env}
    os.kill(int(env["PA_PID"]), signal.SIGTERM)


def test_listen_through_pulseaudio(pulse, recording, tmp_path):
    """Play an example recording into a null sink; listen on its monitor via ALSA `pulse`."""
    fs = recording.sample_rate
    start_s = 10.0
    wav = tmp_path / "excerpt.wav"
    sf.write(wav, recording.audio[:, int(start_s * fs):].T.numpy(), fs)
    proc = subprocess.Popen(listen_cmd("--device", "pulse", "--jsonl"), env=pulse,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        line = ""
        while "listening on" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "listen ended before it started"
        t_play = time.time()
        subprocess.run(["paplay", "--device=vsink", str(wav)], env=pulse, check=True, timeout=120)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert "stopped after" in stderr
    rows = jsonl(stdout)
    # A row is stamped when it is emitted, after its frame ended, so one stamped less
    # than a frame after the playback began holds audio from before it; the offline
    # reference below has only the excerpt's frames.
    rows = [r for r in rows if r["unix_time"] >= t_play + Params().frame_s]
    assert len(rows) >= 6, rows
    # The stream starts before the playback, at a latency the test cannot pin to the
    # sample, so the check is on content: every good frame near one of the excerpt's
    # labelled azimuths (-57.16 deg, then -30.79 deg: the talker on the right, which a
    # swapped channel pair would turn into the left), both of them, in that order.
    lab = recording.labels
    played = lab.end_s > start_s
    truths = np.unique(lab.azimuth_start_deg[played].numpy())
    assert len(truths) == 2
    az = np.array([r["azimuth_deg"] for r in rows])
    nearest = np.abs(az[:, None] - truths[None, :]).argmin(1)
    close = np.abs(az - truths[nearest]) < 10
    # Reference: the same fraction offline on the excerpt, over the frame phases the
    # live stream may have taken; 0.1 of slack for the 16 -> 48 -> 16 kHz round trip.
    pipe = Pipeline(Params())
    offline = []
    for phase in range(0, pipe.hop, pipe.hop // 7):
        track = pipe.estimate(recording.audio[:, int(start_s * fs) + phase:])
        ref = np.degrees(track.azimuth.numpy()[track.good.numpy()])
        offline.append((np.abs(ref[:, None] - truths[None, :]).min(1) < 10).mean())
    assert close.mean() >= min(offline) - 0.1, (az, offline)
    when = np.array([r["unix_time"] for r in rows])
    first = when[close & (truths[nearest] < -45)]
    second = when[close & (truths[nearest] > -45)]
    assert len(first) >= 2 and len(second) >= 2, az
    assert max(first) < min(second)
    assert first[0] - t_play < 4.0   # the first turn's DOA came within its turn
