"""The frequency band of the FFT timings (``min_freq_hz``, ``max_freq_hz``) reaches every
path a correlation is taken on: the stream (row for row), the soft pipeline of gradient
tuning, and the CLI. The correlation itself is checked against numpy in test_itd.py."""
import json
import math

import pytest
import torch
from conftest import assert_stream_rows_equal_estimate

from torchdoa.cli import main
from torchdoa.core.pipeline import Pipeline
from torchdoa.io.config import Params
from torchdoa.io.dataset import example_path, load_dataset
from torchdoa.tuning.gradient import soft_objectives, tuning_frames

FS = 16000


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


@pytest.mark.parametrize("timing", ["phat", "whitened_gcc", "learned_phat"])
def test_stream_rows_equal_estimate_within_a_band(example, timing):
    params = Params(timing=timing, frame_s=0.2, step=0.5, min_freq_hz=200.0, max_freq_hz=5000.0,
                    ear_distance_m=example.ear_distance_m)
    audio = example.recordings[2].audio[:, :6 * FS].float()
    # The band changes the estimates (else the check says nothing of it).
    broad = Pipeline(params.replace(min_freq_hz=0.0, max_freq_hz=0.0), FS).estimate(audio)
    assert not torch.allclose(Pipeline(params, FS).estimate(audio).itd, broad.itd)
    assert_stream_rows_equal_estimate(params, audio, FS, 1e-4)


def test_the_soft_pipeline_sums_the_band_the_hard_one_does(example):
    """At temperatures near 0 the soft objectives are the hard pipeline's: with a band,
    the band's; the band moves them, so it is not the whole band's either."""
    rec = example.recordings[2]
    params = Params(timing="phat_beta", phat_beta=(1.0,) * 4, max_freq_hz=1500.0, low=1.2,
                    high=9.0, ear_distance_m=example.ear_distance_m)
    data = tuning_frames([rec], params, torch.float64)
    args = (data, FS, torch.ones(4, dtype=torch.float64), torch.tensor(params.ear_distance_m),
            torch.tensor(math.log(params.low)), torch.tensor(math.log(params.high)), params.frame_s)
    soft = soft_objectives(*args, lag_temperature=1e-6, select_temperature=1e-6,
                           band_hz=(0.0, 1500.0))["doa"]
    broad = soft_objectives(*args, lag_temperature=1e-6, select_temperature=1e-6)["doa"]
    hard = Pipeline(params, FS).evaluate([rec]).objectives["doa"]
    hard_broad = Pipeline(params.replace(max_freq_hz=0.0), FS).evaluate([rec]).objectives["doa"]
    assert abs(hard - hard_broad) > 0.1 * hard
    # The soft peak is the correlation's maximum without the parabola's refinement, so
    # each soft value is near, not equal to, its hard one, and nearer it than the other.
    assert float(soft) == pytest.approx(hard, rel=0.15)
    assert float(broad) == pytest.approx(hard_broad, rel=0.15)
    assert abs(float(soft) - hard) < abs(float(soft) - hard_broad)
    assert abs(float(broad) - hard_broad) < abs(float(broad) - hard)


def test_cli_takes_the_band_and_refuses_one_past_nyquist(example, capsys):
    assert main(["evaluate", "--timing", "phat", "--max-freq", "4000", "--json"]) == 0
    doa = json.loads(capsys.readouterr().out)["objectives"]["doa"]
    params = Params(max_freq_hz=4000.0, ear_distance_m=example.ear_distance_m)
    assert doa == pytest.approx(Pipeline(params, FS).evaluate(example.recordings).objectives["doa"])
    assert doa != pytest.approx(Pipeline(params.replace(max_freq_hz=0.0), FS)
                                .evaluate(example.recordings).objectives["doa"])
    assert main(["evaluate", "--max-freq", "9000"]) == 2
    assert "Nyquist" in capsys.readouterr().err
    assert main(["evaluate", "--min-freq", "3000", "--max-freq", "2000"]) == 2
    assert "max_freq_hz" in capsys.readouterr().err
