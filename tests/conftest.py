from pathlib import Path

import numpy as np
import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
KEMAR = SHARED / "data" / "kemar-dev"


@pytest.fixture(scope="session")
def kemar():
    if not (KEMAR / "dataset.json").is_file():
        pytest.skip(f"kemar-dev not found at {KEMAR} (../shared is absent)")
    from torchdoa.dataset import load_dataset

    return load_dataset(KEMAR)


@pytest.fixture(scope="session")
def speech(kemar):
    """A 2 s stretch of real speech (left ear of r01, inside its first label row)."""
    rec = kemar.recordings[0]
    start = float(rec.labels.start_s[0])
    i = int(start * rec.sample_rate)
    return rec.audio[0, i:i + 2 * rec.sample_rate].double().numpy()


def fractional_delay(x: np.ndarray, delay: float) -> np.ndarray:
    """Delay ``x`` by ``delay`` samples with a frequency-domain shift (circular)."""
    n = len(x)
    f = np.fft.rfftfreq(n)
    return np.fft.irfft(np.fft.rfft(x) * np.exp(-2j * np.pi * f * delay), n)


def stereo_with_delay(src: np.ndarray, delay: float, snr_db: float, rng) -> torch.Tensor:
    """Left = src, right = src delayed by ``delay`` samples, white noise at ``snr_db``."""
    left = src
    right = fractional_delay(src, delay)
    p = np.mean(src ** 2)
    noise = rng.standard_normal((2, len(src))) * np.sqrt(p / 10 ** (snr_db / 10))
    return torch.from_numpy(np.stack([left, right]) + noise)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
