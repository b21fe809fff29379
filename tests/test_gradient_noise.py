"""Gradient tuning of the noise-aware weightings' options (issue 15): the soft
pipeline's gradients reach the noise time constant, the SNR gain's floor and
over-subtraction and the whitening's loading."""
import dataclasses
import json
import math

import pytest
import torch
from conftest import CONFIGS

from torchdoa.cli import main
from torchdoa.core.frame_model import geometry_of
from torchdoa.core.pipeline import Pipeline
from torchdoa.io.config import Params, load_params
from torchdoa.io.dataset import example_path, load_dataset
from torchdoa.tuning.gradient import (
    NOISE_TUNABLE,
    gradient_tune,
    noise_option_values,
    set_noise_options,
    soft_objectives,
    tuning_frames,
)
from torchdoa.weightings import get_weighting

START = {"noise_tc_s": 0.8, "snr_floor": 0.2, "snr_oversubtraction": 2.0, "whiten_loading": 0.05}


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


@pytest.mark.parametrize("timing", sorted(NOISE_TUNABLE))
def test_soft_objective_gradients_in_the_noise_options_match_finite_differences(example, timing):
    recs = example.split("train")[:2]
    cut = [dataclasses.replace(r, audio=r.audio[:, : 6 * r.sample_rate]) for r in recs]
    params = Params(frame_s=0.2, step=0.5, timing=timing, noise_window_s=1.0,
                    ear_distance_m=example.ear_distance_m)
    data = tuning_frames(cut, params, torch.float64)
    geometry = geometry_of(params, 16000)
    cls = get_weighting(timing)
    weighting = cls(geometry, **{k: getattr(params, k) for k in cls.options})
    hop_s = geometry.hop / 16000
    names = list(NOISE_TUNABLE[timing])
    start = []
    for k in names:
        v = START[k]
        start.append(torch.tensor(math.log(v) if NOISE_TUNABLE[timing][k] == "positive"
                                  else math.log(v / (1 - v)), dtype=torch.float64,
                                  requires_grad=True))
    ear = torch.tensor(params.ear_distance_m, dtype=torch.float64)
    lo = torch.tensor(math.log(1.5), dtype=torch.float64)
    hi = torch.tensor(math.log(7.0), dtype=torch.float64)

    def f(*theta):
        set_noise_options(weighting, noise_option_values(dict(zip(names, theta, strict=True)),
                                                          timing), hop_s)
        return soft_objectives(data, 16000, None, ear, lo, hi, params.frame_s, lam=0.5,
                               select_temperature=0.3, weighting=weighting)["doa"]

    grads = torch.autograd.grad(f(*start), start)
    # The noise estimate is in the correlation: the time constant moves the objective.
    assert abs(float(grads[0])) > 0
    assert torch.autograd.gradcheck(f, tuple(start), eps=1e-6, atol=1e-6, rtol=1e-2)


def test_soft_correlation_with_the_options_set_equals_the_pipeline(example):
    """The soft path's correlation is the hard pipeline's: with its tensors set from
    the options, the argmax lag of each frame equals the ITD the pipeline estimates
    (to its sub-sample refinement)."""
    from torchdoa.functional.itd import lag_basis, peak_lag
    from torchdoa.tuning.gradient import noise_correlations

    rec = example.recordings[2]
    params = Params(frame_s=0.2, step=0.5, timing="whitened_gcc", noise_tc_s=0.7,
                    whiten_loading=0.03, ear_distance_m=example.ear_distance_m)
    data = tuning_frames([rec], params, torch.float32)[0]
    geometry = geometry_of(params, 16000)
    cls = get_weighting("whitened_gcc")
    weighting = cls(geometry)  # the defaults, then the options put in as tensors
    set_noise_options(weighting, {"noise_tc_s": torch.tensor(0.7, dtype=torch.float64),
                                  "whiten_loading": torch.tensor(0.03, dtype=torch.float64)},
                      geometry.hop / 16000)
    basis = lag_basis(2 * geometry.frame_length, geometry.max_lag, torch.float32)
    lag = peak_lag(noise_correlations(data, weighting, basis).double())
    track = Pipeline(params, 16000).estimate(rec.audio)
    torch.testing.assert_close(lag / 16000, track.itd.double(), atol=2e-6, rtol=0)


def test_gradient_tune_keeps_the_noise_timing_and_its_best_is_what_evaluate_gives(kemar):
    """From whitened_gcc at its defaults on the robot-noise recordings, the descent
    tunes the noise options and the thresholds (no band exponents) and lowers the hard
    joint objective that the pipeline, run again on the result, reproduces."""
    recs = [r for r in kemar.recordings if r.id in ("r05", "r08")]
    start = load_params(CONFIGS / "paper_best.toml").replace(
        timing="whitened_gcc", ear_distance_m=kemar.ear_distance_m)
    res = gradient_tune(recs, start, "joint", steps=30, eval_every=10, progress=False,
                        tune_ear_distance=False)
    best = res.best_params
    assert best.timing == "whitened_gcc" and best.phat_beta == ()
    assert res.best_value < res.start_value
    assert (best.noise_tc_s, best.whiten_loading) != (start.noise_tc_s, start.whiten_loading)
    again = Pipeline(best, kemar.sample_rate).evaluate(recs).objectives["joint"]
    assert again == pytest.approx(res.best_value)


def test_optimize_gradient_writes_the_tuned_noise_options(tmp_path, capsys):
    out = tmp_path / "tuned.toml"
    assert main(["optimize", "--method", "gradient", "--steps", "4", "--eval-every", "2",
                 "--config", str(CONFIGS / "paper_best.toml"), "--timing", "snr_weighted_phat",
                 "--objective", "joint", "--write-config", str(out), "--json",
                 "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    p = load_params(out)
    assert p.timing == "snr_weighted_phat"
    for k in ("noise_tc_s", "snr_floor", "snr_oversubtraction"):
        assert getattr(p, k) == pytest.approx(res["best"]["params"][k])
    ev = Pipeline(p, 16000).evaluate(load_dataset(example_path()).split("train"))
    assert ev.objectives["joint"] == pytest.approx(res["best"]["objective"])


def test_optimize_gradient_validate_reports_each_folds_noise_options(capsys):
    """--validate: the report says what each fold's descent chose, its noise options
    included, and each recording's held-out score is the pipeline's under them."""
    assert main(["optimize", "--method", "gradient", "--steps", "2", "--eval-every", "1",
                 "--config", str(CONFIGS / "paper_best.toml"), "--timing", "whitened_gcc",
                 "--validate", "loo", "--fixed-ear-distance", "--objective", "joint", "--json",
                 "--no-progress"]) == 0
    v = json.loads(capsys.readouterr().out)["validation"]
    recs = {r.id: r for r in load_dataset(example_path()).recordings}
    assert set(v["chosen"]) == set(recs)
    for rid, chosen in v["chosen"].items():
        assert chosen["timing"] == "whitened_gcc"
        assert [chosen["low"], chosen["high"]] == v["thresholds"][rid]
        p = load_params(CONFIGS / "paper_best.toml").replace(**chosen)
        got = Pipeline(p, 16000).evaluate([recs[rid]]).recordings[0]
        assert got.f1 == pytest.approx(v["held_out"]["recordings"][rid]["f1"])
