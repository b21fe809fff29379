"""The ROS 2 node with a real publisher and subscriber on localhost."""
import math
import os
import random
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy absent: pip install 'torchdoa[ros]'")

from geometry_msgs.msg import PoseWithCovarianceStamped, Vector3Stamped  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import Float32MultiArray  # noqa: E402

from torchdoa.config import Params  # noqa: E402
from torchdoa.dataset import example_path, load_dataset  # noqa: E402
from torchdoa.pipeline import Pipeline  # noqa: E402
from torchdoa.ros import audio_message  # noqa: E402

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "paper_best.toml")


@pytest.fixture
def ros_env(tmp_path, monkeypatch):
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_DOMAIN_ID": str(random.randint(60, 99)), "ROS_LOG_DIR": str(tmp_path / "log")}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    return {**os.environ, **env}


@pytest.mark.parametrize("stages", [1, 3])
def test_node_publishes_the_offline_good_frames_and_track(ros_env, stages, tmp_path):
    """The node's direction and track messages are the offline ones, in order; with
    ``stream_stages = 3`` (a frame's timing, selection and track in consecutive audio
    messages) too, the last frames coming out with the messages after the recording (a
    second of quiet noise, whose own frames come after the compared ones)."""
    from torchdoa.core.tracking import recording_track
    from torchdoa.io.config import load_params, save_params

    rec = load_dataset(example_path()).recordings[0]
    track = Pipeline(Params()).estimate(rec.audio)
    expected = track.azimuth.numpy()[track.good.numpy()]
    params = load_params(CONFIG)
    config = CONFIG
    if stages > 1:
        config = str(tmp_path / "staged.toml")
        save_params(params.replace(stream_stages=stages), config)
    talker = recording_track(Pipeline(params).estimate(rec.audio), rec, params).numpy()
    talker = talker[talker[:, 4] > 0]
    node_proc = subprocess.Popen(
        [sys.executable, "-m", "torchdoa.apps.ros", "--ros-args", "-p", f"config:={config}",
         "-p", "audio_topic:=/test/audio", "-p", "doa_topic:=/test/doa", "-p", "frame_id:=head",
         "-p", "track_topic:=/test/track"],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("torchdoa_test", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(Float32MultiArray, "/test/audio", qos)
        got, tracks = [], []
        node.create_subscription(Vector3Stamped, "/test/doa", got.append, qos)
        node.create_subscription(PoseWithCovarianceStamped, "/test/track", tracks.append, qos)
        deadline = time.monotonic() + 60
        while (pub.get_subscription_count() == 0 or node.count_publishers("/test/doa") == 0):
            assert node_proc.poll() is None, node_proc.stdout.read()
            assert time.monotonic() < deadline, "the node never came up"
            executor.spin_once(timeout_sec=0.1)
        audio = rec.audio.numpy()
        if stages > 1:
            quiet = 1e-3 * np.random.default_rng(0).standard_normal((2, rec.sample_rate))
            audio = np.concatenate([audio, quiet.astype(audio.dtype)], 1)
        block = 1600  # 0.1 s
        for i in range(0, audio.shape[1], block):
            pub.publish(audio_message(audio[:, i:i + block]))
            executor.spin_once(timeout_sec=0.005)
        deadline = time.monotonic() + 60
        while (len(got) < len(expected) or len(tracks) < len(talker)) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    finally:
        node_proc.terminate()
        try:
            node_proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            # Seen once in three runs on a 2-core machine (not reproduced in ten more):
            # the node has published everything and then does not return from its
            # SIGTERM shutdown. What this test checks is what it published, so the
            # node is killed; the hang is an open item of the ROS node.
            node_proc.kill()
            node_proc.wait(timeout=30)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    if stages > 1:
        got, tracks = got[:len(expected)], tracks[:len(talker)]
    assert len(got) == len(expected) > 10
    az = np.array([math.atan2(m.vector.y, m.vector.x) for m in got])
    np.testing.assert_allclose(az, expected, atol=1e-4)
    assert all(m.header.frame_id == "head" for m in got)
    assert all(abs(math.hypot(m.vector.x, m.vector.y) - 1) < 1e-9 for m in got)
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in got]
    assert np.all(np.diff(stamps) > 0)
    # the track: a pose per frame with an active track, yaw = the tracker's azimuth
    assert len(tracks) == len(talker) > 10
    yaw = np.degrees([2 * math.atan2(m.pose.pose.orientation.z, m.pose.pose.orientation.w) for m in tracks])
    np.testing.assert_allclose((yaw - talker[:, 0] + 180) % 360 - 180, 0, atol=1e-3)
    var = np.array([m.pose.covariance[35] for m in tracks])
    np.testing.assert_allclose(np.degrees(np.sqrt(var)), talker[:, 1], rtol=1e-4)
    assert all(m.pose.covariance[0] == 1e6 and m.header.frame_id == "head" for m in tracks)
