"""The silero-vad selector: frame probabilities from its chunk probabilities."""
import numpy as np
import pytest
import torch

from torchdoa.config import Params
from torchdoa.dataset import example_path, load_dataset
from torchdoa.pipeline import Pipeline
from torchdoa.vad import frame_speech_probability, silero_ratio

FS = 16000


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_frame_speech_probability_by_hand():
    rng = np.random.default_rng(2)
    probs = torch.from_numpy(rng.random(40))
    L, H, n_frames = 1700, 900, 20
    got = frame_speech_probability(probs, 512, L, H, n_frames).numpy()
    for i in range(n_frames):
        s = i * H
        inside = [j for j in range(40) if j * 512 >= s and (j + 1) * 512 <= s + L]
        assert got[i] == pytest.approx(np.mean(probs.numpy()[inside]))
    # A frame shorter than two chunks takes the last chunk that ends inside it.
    short = frame_speech_probability(probs, 512, 600, 300, 4).numpy()
    np.testing.assert_allclose(short, [probs[0], probs[0], probs[1], probs[1]])


def test_silero_finds_the_labelled_speech(example):
    rec = example.recordings[0]
    p = Params(voice="silero", frame_s=0.2, step=0.5)
    pipe = Pipeline(p, FS)
    ratio = silero_ratio(rec.audio, FS, pipe.frame_length, pipe.hop)
    track = pipe.estimate(rec.audio)
    torch.testing.assert_close(track.ratio, ratio.float())
    from torchdoa.metrics import label_frames

    lab = rec.labels
    speech, _ = label_frames(track.times, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                             lab.azimuth_end_deg)
    assert float(ratio[speech].mean()) > 0.6
    assert float(ratio[~speech].mean()) < 0.3
    with pytest.raises(ValueError, match="16000 or 8000"):
        silero_ratio(rec.audio, 44100, 4410, 2205)
