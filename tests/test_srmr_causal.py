"""The causal SRMR selector: the SRMR of the history window ending with each frame."""
import numpy as np
import pytest
import torch
from scipy.signal import hilbert
from test_voice import dtft_band_energies

from torchdoa.config import Params
from torchdoa.dataset import example_path, load_dataset
from torchdoa.framing import history_frames
from torchdoa.pipeline import Pipeline

FS = 16000


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_history_frames_end_with_each_frame():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.standard_normal(1000))
    h = history_frames(x, 100, 37, 250)
    n = (1000 - 100) // 37 + 1
    assert h.shape == (n, 250)
    padded = np.concatenate([np.zeros(150), x.numpy()])
    for i in range(n):
        np.testing.assert_array_equal(h[i].numpy(), padded[i * 37: i * 37 + 250])
    with pytest.raises(ValueError, match="shorter than the frame"):
        history_frames(x, 100, 37, 50)


def numpy_srmr(mono: np.ndarray, fs: float) -> float:
    """SRMR of one window by scipy's Hilbert envelope and a direct DTFT integral."""
    e = dtft_band_energies(np.abs(hilbert(mono)), fs, df=0.05)
    return e[:4].sum() / e[4:].sum()


def test_causal_srmr_is_the_srmr_of_the_history_window(example):
    rec = example.recordings[0]
    audio = rec.audio[:, : 4 * FS].double()
    p = Params(voice="srmr_causal", frame_s=0.2, step=0.9, history_s=0.5)
    _, ratio = Pipeline(p, FS, torch.float64).features(audio)
    mono = 0.5 * (audio[0] + audio[1]).numpy()
    L, H, W = 3200, 2880, 8000
    padded = np.concatenate([np.zeros(W - L), mono])
    for i in (0, 2, 5, len(ratio) - 1):
        ref = numpy_srmr(padded[i * H: i * H + W], FS)
        assert float(ratio[i]) == pytest.approx(ref, rel=1e-3)
    # With a history no longer than the frame it is the paper's SRMR.
    _, plain = Pipeline(p.replace(voice="srmr"), FS, torch.float64).features(audio)
    _, short = Pipeline(p.replace(history_s=0.1), FS, torch.float64).features(audio)
    torch.testing.assert_close(short, plain)
