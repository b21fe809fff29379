"""A method registered from outside the package runs everywhere the built-in ones do:
estimate, the grid, TPE, and the TorchScript and pt2 streaming modules."""
import math

import numpy as np
import pytest
import torch
from torch import Tensor

from torchdoa import Params, Pipeline, StreamingDOA, load_dataset, register_selector
from torchdoa.config import SearchSpace
from torchdoa.core.streaming import export_program, initial_state, script
from torchdoa.dataset import example_path
from torchdoa.selectors import SELECTORS, Selector
from torchdoa.tuning.grid import grid_search, threshold_pairs
from torchdoa.tuning.tpe import tpe_search


class ToyFramePower(Selector):
    """Mean power of both channels of the frame: ``low < power < high`` keeps it."""

    name = "toy_power"

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        return frames.square().mean(-1).mean(-1).unsqueeze(-1)


register_selector(ToyFramePower)
TOY = Params(voice="toy_power", timing="phat", frame_s=0.3, step=0.5, low=1e-5, high=1.0)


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
    res = grid_search(recs, space, base, dtype=torch.float64, progress=False, keep_all="joint")
    pairs = threshold_pairs(space).tolist()
    n_finite = 0
    for fi, f in enumerate(res.frames):
        for si, s in enumerate(res.steps):
            for pi, (lo, hi) in enumerate(pairs):
                p = base.replace(voice="toy_power", timing="phat", frame_s=f, step=s, low=lo,
                                 high=hi)
                ref = Pipeline(p, example.sample_rate, torch.float64).evaluate(recs)
                ref = ref.objectives["joint"]
                got = float(res.all_values[0, 0, fi, si, pi])
                assert math.isinf(got) if math.isinf(ref) else got == pytest.approx(ref, rel=1e-9)
                n_finite += math.isfinite(ref)
    assert n_finite > 5
    tpe = tpe_search(recs, "joint", SearchSpace(voice=("toy_power",), timing=("phat",)), base,
                     n_trials=8, seed=0, storage=str(tmp_path / "toy.journal"), progress=False)
    for trial in tpe.trials:
        p = base.replace(voice="toy_power", timing="phat", frame_s=round(trial.params["frame_s"], 10),
                         step=round(trial.params["step"], 10), low=trial.user_attrs["low"],
                         high=trial.user_attrs["high"])
        if not 0 < p.low < p.high:
            continue
        ref = Pipeline(p, example.sample_rate).evaluate(recs).objectives["joint"]
        assert math.isinf(trial.value) if math.isinf(ref) else trial.value == pytest.approx(
            ref, rel=1e-4)


def test_streaming_with_a_registered_selector(example):
    rec = example.recordings[1]
    audio = rec.audio.float()
    track = Pipeline(TOY, rec.sample_rate).estimate(audio)
    ref = torch.stack([track.times.float(), track.itd, track.azimuth, track.ratio,
                       track.good.float()], 1)
    module = script(StreamingDOA(TOY, rec.sample_rate))
    rows = torch.cat([module(c) for c in torch.split(audio, 160, -1)])
    torch.testing.assert_close(rows, ref, rtol=1e-5, atol=1e-6)
    step = export_program(StreamingDOA(TOY, rec.sample_rate)).module()
    stream = StreamingDOA(TOY, rec.sample_rate)
    state = initial_state(stream.frame_length, stream.buffer_length, stream.previous_width)
    got = []
    for c in torch.split(audio, 1000, -1):
        out, valid, *state = step(c, *state)
        got.append(out[valid])
    torch.testing.assert_close(torch.cat(got), ref, rtol=1e-5, atol=1e-6)
