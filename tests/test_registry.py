"""Methods registered from outside the package run everywhere the built-in ones do:
estimate, the grid, TPE, and the TorchScript and pt2 streaming modules. A toy selector
(frame power) and a toy stateful weighting (PHAT normalised by a running mean of the
cross-spectra, whose state crosses blocks, chunks and the lattice's steps)."""
import math
from typing import Tuple

import numpy as np
import pytest
import torch
from conftest import (
    assert_grid_equals_pipeline,
    assert_stream_rows_equal_estimate,
    assert_trials_equal_pipeline,
)
from torch import Tensor

from torchdoa import (
    Params,
    Pipeline,
    load_dataset,
    register_selector,
    register_weighting,
)
from torchdoa.config import SearchSpace
from torchdoa.dataset import example_path
from torchdoa.functional import cross_spectrum, lags_from_cross_spectrum
from torchdoa.selectors import SELECTORS, Selector
from torchdoa.tuning.tpe import tpe_search
from torchdoa.weightings import WEIGHTINGS, Weighting


class ToyFramePower(Selector):
    """Mean power of both channels of the frame: ``low < power < high`` keeps it."""

    name = "toy_power"

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        return frames.square().mean(-1).mean(-1).unsqueeze(-1)


DECAY = 0.6


class ToyRunningPHAT(Weighting):
    """``psi_t = 1 / |M_t|``, ``M_t = a M_(t-1) + (1 - a) G_t`` the running mean of the
    cross-spectra up to frame ``t``: the carried state is ``M`` (real, imaginary)."""

    name = "toy_running_phat"
    stateful = True

    def __init__(self, geometry):
        super().__init__(geometry)
        self.decay = DECAY

    def state_width(self) -> int:
        return 2 * (self.frame_length + 1)

    def sequence(self, frames: Tensor, spectra: Tensor, basis: Tensor,
                 state: Tensor) -> Tuple[Tensor, Tensor]:
        gr, gi = cross_spectrum(spectra)
        bins = gr.size(-1)
        # M_t = a^(t+1) M_(-1) + (1 - a) sum_(s<=t) a^(t-s) G_s as one matrix product: a
        # loop over frames would fix the frame count in torch.export's program.
        t = torch.arange(gr.size(-2), dtype=gr.dtype, device=gr.device)
        age = t.unsqueeze(-1) - t.unsqueeze(0)
        log_a = math.log(self.decay)
        mix = torch.where(age >= 0, (1.0 - self.decay) * torch.exp(age.clamp(min=0) * log_a),
                          torch.zeros_like(age))
        carried = (mix @ torch.cat([gr, gi], -1)
                   + torch.exp((t + 1.0) * log_a).unsqueeze(-1) * state.unsqueeze(-2))
        inv = 1.0 / (torch.hypot(carried[..., :bins], carried[..., bins:]) + 1e-12)
        return lags_from_cross_spectrum(gr * inv, gi * inv, basis), carried


register_selector(ToyFramePower)
register_weighting(ToyRunningPHAT)
TOY = Params(voice="toy_power", timing="phat", frame_s=0.3, step=0.5, low=1e-5, high=1.0)
STATEFUL = Params(voice="po", timing="toy_running_phat", frame_s=0.2, step=0.5)


def running_phat_itd(audio: np.ndarray, length: int, hop: int, max_lag: int, fs: int,
                     decay: float) -> np.ndarray:
    """numpy reference of the toy weighting: every frame's parabola-refined peak lag."""
    n_fft, out, mean = 2 * length, [], 0.0
    for start in range(0, audio.shape[1] - length + 1, hop):
        spec = np.fft.rfft(audio[:, start:start + length], n_fft)
        g = spec[0] * np.conj(spec[1])
        mean = decay * mean + (1 - decay) * g
        r = np.fft.irfft(g / (np.abs(mean) + 1e-12), n_fft)
        corr = np.array([r[(-j) % n_fft] for j in range(-max_lag, max_lag + 1)])
        i = int(np.argmax(corr))
        lag = float(i - max_lag)
        if 0 < i < len(corr) - 1:
            y0, y1, y2 = corr[i - 1], corr[i], corr[i + 1]
            if y0 - 2 * y1 + y2 < 0:
                lag += 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
        out.append(lag / fs)
    return np.array(out)


@pytest.fixture(scope="module", autouse=True)
def unregister_toys():
    """The toys stay registered for this file's tests only."""
    yield
    SELECTORS.pop(ToyFramePower.name, None)
    WEIGHTINGS.pop(ToyRunningPHAT.name, None)


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_registered_selector_is_a_valid_voice():
    assert "toy_power" in SELECTORS
    with pytest.raises(ValueError, match="voice must be one of"):
        Params(voice="no_such_selector")


def test_estimate_with_a_registered_selector(example):
    rec = example.recordings[0]
    track = Pipeline(TOY, rec.sample_rate, torch.float64).estimate(rec.audio)
    a = rec.audio.double().numpy()
    L, H = 4800, 2400
    ref = [np.mean(a[:, i:i + L] ** 2) for i in range(0, a.shape[1] - L + 1, H)]
    np.testing.assert_allclose(track.ratio.numpy(), ref, rtol=1e-12)
    assert track.good.tolist() == [1e-5 < r < 1.0 for r in ref]


def test_grid_and_tpe_with_a_registered_selector(example, tmp_path):
    recs = example.split("train")
    space = SearchSpace(voice=("toy_power",), timing=("phat",), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), low=(0.0, 0.002, 0.001), high=(0.001, 0.01, 0.003))
    base = Params(ear_distance_m=example.ear_distance_m)
    assert assert_grid_equals_pipeline(recs, space, base) > 5
    tpe = tpe_search(recs, "joint", SearchSpace(voice=("toy_power",), timing=("phat",)), base,
                     n_trials=8, seed=0, storage=str(tmp_path / "toy.journal"), progress=False)
    assert_trials_equal_pipeline(recs, tpe.trials, base, rel=1e-4)


def test_streaming_with_a_registered_selector(example):
    rec = example.recordings[1]
    assert_stream_rows_equal_estimate(TOY, rec.audio.float(), rec.sample_rate)


def test_registered_weighting_is_a_valid_timing():
    assert "toy_running_phat" in WEIGHTINGS
    with pytest.raises(ValueError, match="timing must be one of"):
        Params(timing="no_such_weighting")


def test_estimate_with_a_stateful_weighting(example):
    rec = example.recordings[0]
    pipe = Pipeline(STATEFUL, rec.sample_rate, torch.float64)
    track = pipe.estimate(rec.audio)
    ref = running_phat_itd(rec.audio.double().numpy(), pipe.frame_length, pipe.hop,
                           pipe.max_lag, rec.sample_rate, DECAY)
    np.testing.assert_allclose(track.itd.numpy(), ref, rtol=0, atol=1e-9)
    # The state matters: plain PHAT (psi = 1 / |G_t|) differs on some frames.
    plain = Pipeline(STATEFUL.replace(timing="phat"), rec.sample_rate, torch.float64)
    assert not torch.allclose(plain.estimate(rec.audio).itd, track.itd, atol=1e-6)
    # Blocks of 7 frames carry the state across their boundaries.
    tau, _, _ = pipe.model.offline(rec.audio.double(), block=7)
    torch.testing.assert_close(tau[0], track.itd, rtol=0, atol=1e-12)


def test_grid_and_tpe_with_a_stateful_weighting(example, tmp_path):
    recs = example.split("train")
    # Steps 0.5 and 1.0 share a lattice; the stateful ITDs run over each step's frames.
    space = SearchSpace(voice=("po",), timing=("toy_running_phat", "phat"),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(1.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=example.ear_distance_m)
    assert assert_grid_equals_pipeline(recs, space, base) > 5
    tpe = tpe_search(recs, "joint", SearchSpace(voice=("po",), timing=("toy_running_phat",),
                                                frame_s=(0.2, 0.3, 0.1), step=(0.25, 1.0, 0.25)),
                     base, n_trials=10, seed=0, storage=str(tmp_path / "w.journal"),
                     progress=False)
    assert len({round(t.params["step"], 10) for t in tpe.trials}) > 1
    assert assert_trials_equal_pipeline(recs, tpe.trials, base, rel=1e-4) > 0


def test_streaming_with_a_stateful_weighting(example):
    rec = example.recordings[1]
    audio = rec.audio.float()
    assert_stream_rows_equal_estimate(STATEFUL, audio, rec.sample_rate)
