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


@pytest.mark.parametrize("inner", ["srmr", "srmr+confidence"])
def test_silero_gate_is_its_selector_where_silero_hears_speech(example, inner):
    """``<inner>+silero``'s ratio is ``inner``'s where silero-vad's frame probability
    (from the silero selector itself) exceeds ``min_speech_probability``, else 0; the
    gate keeps no frame outside the labelled speech that ``inner`` would not, and drops
    some that it would."""
    from torchdoa.metrics import label_frames

    rec = example.recordings[0]
    p = Params(frame_s=0.2, step=0.5, min_confidence=1.5, min_speech_probability=0.7)
    plain = Pipeline(p.replace(voice=inner), FS, torch.float64).estimate(rec.audio)
    prob = Pipeline(p.replace(voice="silero"), FS, torch.float64).estimate(rec.audio).ratio
    gated = Pipeline(p.replace(voice=f"{inner}+silero"), FS, torch.float64).estimate(rec.audio)
    ref = torch.where(prob > 0.7, plain.ratio, torch.zeros_like(plain.ratio))
    torch.testing.assert_close(gated.ratio, ref, rtol=0, atol=0)
    lab = rec.labels
    speech, _ = label_frames(plain.times, lab.start_s, lab.end_s, lab.azimuth_start_deg,
                             lab.azimuth_end_deg)
    assert int((gated.good & ~speech).sum()) < int((plain.good & ~speech).sum())
    assert not bool((gated.good & ~plain.good).any())
    assert int((gated.good & speech).sum()) > 0.8 * int((plain.good & speech).sum())
    with pytest.raises(ValueError, match="min_speech_probability"):
        Params(min_speech_probability=1.0)


def test_silero_gate_cannot_gate_a_stream_selector():
    from torchdoa.selectors import get_selector
    from torchdoa.selectors.gated import silero_gated

    with pytest.raises(ValueError, match="whole stream"):
        silero_gated(get_selector("silero"))


def test_grid_with_the_silero_gate(example):
    """The grid's counts of a silero-gated selector equal the pipeline's evaluation."""
    from conftest import assert_grid_equals_pipeline

    from torchdoa import SearchSpace

    space = SearchSpace(voice=("srmr+silero",), timing=("phat", "scot"),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(1.0, 2.0, 0.5), high=(4.0, 7.0, 3.0))
    base = Params(ear_distance_m=example.ear_distance_m)
    assert assert_grid_equals_pipeline(example.split("train"), space, base) > 10
