"""Gradient tuning of the soft pipeline, and the selector comparison."""
import dataclasses
import json
import math

import pytest
import torch
from conftest import CONFIGS

from torchdoa.cli import main
from torchdoa.compare import candidate_pairs, fit_thresholds
from torchdoa.config import Params, load_params
from torchdoa.dataset import example_path, load_dataset
from torchdoa.learn import gradient_tune, soft_objectives, tuning_frames
from torchdoa.metrics import scores, weighted_objectives
from torchdoa.pipeline import Pipeline


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_soft_objective_gradients_match_finite_differences(example):
    recs = [r for r in example.split("train")][:2]
    cut = [dataclasses.replace(r, audio=r.audio[:, : 6 * r.sample_rate]) for r in recs]
    params = Params(frame_s=0.2, step=0.9, ear_distance_m=example.ear_distance_m)
    data = tuning_frames(cut, params, torch.float64)
    gen = torch.Generator().manual_seed(0)
    beta = (0.3 + 0.6 * torch.rand(6, generator=gen, dtype=torch.float64)).requires_grad_()
    ear = torch.tensor(params.ear_distance_m, dtype=torch.float64, requires_grad=True)
    lo = torch.tensor(math.log(1.5), dtype=torch.float64, requires_grad=True)
    hi = torch.tensor(math.log(7.0), dtype=torch.float64, requires_grad=True)

    for name in ("joint_reg", "classification", "doa"):
        def f(b, d, a, z, name=name):
            return soft_objectives(data, 16000, b, d, a, z, params.frame_s, lam=0.5,
                                   select_temperature=0.3)[name]

        assert torch.autograd.gradcheck(f, (beta, ear, lo, hi), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_gradient_tuning_lowers_the_hard_joint_objective(kemar):
    recs = kemar.split("train")
    start = load_params(CONFIGS / "paper_best.toml").replace(ear_distance_m=kemar.ear_distance_m)
    res = gradient_tune(recs, start, "joint", steps=200, eval_every=20, progress=False)
    before = Pipeline(start, kemar.sample_rate).evaluate(recs).objectives["joint"]
    assert res.start_value == pytest.approx(before)
    after = Pipeline(res.best_params, kemar.sample_rate).evaluate(recs).objectives["joint"]
    assert after == pytest.approx(res.best_value)
    assert after < 0.9 * before
    assert res.best_params.timing == "phat_beta" and len(res.best_params.phat_beta) == 16


def test_optimize_gradient_cli(tmp_path, capsys):
    out = tmp_path / "tuned.toml"
    assert main(["optimize", "--method", "gradient", "--steps", "6", "--eval-every", "3",
                 "--config", str(CONFIGS / "paper_best.toml"), "--objective", "joint",
                 "--write-config", str(out), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["method"] == "gradient" and res["n_evaluated"] == 1 + 6 + 2
    p = load_params(out)
    # The best is the start (phat) or a tuned phat_beta, as the JSON says.
    assert p.timing == res["best"]["params"]["timing"]
    assert list(p.phat_beta) == pytest.approx(res["best"]["params"]["phat_beta"])
    ev = Pipeline(p, 16000).evaluate(load_dataset(example_path()).split("train"))
    assert ev.objectives["joint"] == pytest.approx(res["best"]["objective"])


def test_fit_thresholds_is_the_best_candidate(example):
    recs = example.split("train")
    params = Params(frame_s=0.2, ear_distance_m=example.ear_distance_m)
    tracks = [Pipeline(params, 16000, torch.float64).estimate(r.audio) for r in recs]
    from torchdoa.metrics import label_frames

    ratios, speech, sq = [], [], []
    for r, t in zip(recs, tracks, strict=True):
        s, truth = label_frames(t.times, r.labels.start_s, r.labels.end_s,
                                r.labels.azimuth_start_deg, r.labels.azimuth_end_deg)
        ratios.append(t.ratio)
        speech.append(s)
        sq.append((t.azimuth - truth).square())
    w = torch.tensor([r.weight for r in recs], dtype=torch.float64)
    low, high = fit_thresholds(ratios, speech, sq, w, 0.2, "joint")
    best = math.inf
    for lo, hi in candidate_pairs(ratios).tolist():  # by hand, pair by pair
        f1, mse, fail = [], [], []
        for r, s, e in zip(ratios, speech, sq, strict=True):
            g = (r > lo) & (r < hi)
            sc = scores(g.sum(), s.sum(), (g & s).sum(), torch.where(g & s, e, 0 * e).sum())
            f1.append(sc["f1"])
            mse.append(sc["mse"])
            fail.append(sc["failed"])
        v = float(weighted_objectives(torch.stack(f1), torch.stack(mse), torch.stack(fail), w,
                                      0.2)["joint"])
        best = min(best, v)
    p = params.replace(low=low, high=high) if low > 0 else None
    if p is not None:
        got = Pipeline(p, 16000, torch.float64).evaluate(recs).objectives["joint"]
        assert got == pytest.approx(best, rel=1e-9)


def test_compare_cli(capsys, tmp_path):
    png = tmp_path / "compare.png"
    assert main(["compare", "--frames", "0.2", "--selectors", "srmr,srmr_causal,learned,silero",
                 "--epochs", "30", "--json", "--no-progress", "--plot", str(png)]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["selector"] for r in rows] == ["paper", "srmr", "srmr_causal", "learned", "silero"]
    assert png.stat().st_size > 10_000
    # The reference row is the paper's config as `torchdoa evaluate` scores it.
    assert main(["evaluate", "--config", str(CONFIGS / "paper_best.toml"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert rows[0]["f1"] == pytest.approx(-ev["objectives"]["classification"])
    assert rows[0]["mse"] == pytest.approx(ev["objectives"]["doa"])
    for r in rows:
        assert 0 <= r["f1"] <= 1 and r["n_onsets"] > 0
    assert main(["compare", "--selectors", "bogus"]) == 2


def test_train_selector_cli(tmp_path):
    from torchdoa.selector import load_selector, selector_meta

    out = tmp_path / "sel.pt"
    assert main(["train-selector", "-o", str(out), "--frames", "0.2", "--steps", "0.9",
                 "--epochs", "20", "--no-progress"]) == 0
    meta = selector_meta(out)
    assert meta["frames_s"] == [0.2] and meta["tolerance_deg"] == 5.0 and meta["n_frames"] > 100
    sel = load_selector(out)
    track = Pipeline(Params(voice="learned", frame_s=0.2, low=0.5, high=2.0,
                            selector_model=str(out)), 16000).estimate(
        load_dataset(example_path()).recordings[0].audio)
    assert bool(((track.ratio >= 0) & (track.ratio <= 1)).all())
    assert sum(p.numel() for p in sel.parameters()) > 1000


def test_early_stopping_split_takes_every_third_training_recording():
    from torchdoa.tuning.gradient import early_stopping_split

    assert early_stopping_split([0, 1, 2, 3, 4, 5, 6]) == ([0, 1, 3, 4, 6], [2, 5])
    assert early_stopping_split([4, 7]) == ([4], [7])
    with pytest.raises(ValueError, match="at least 2"):
        early_stopping_split([3])


def test_gradient_validation_scores_checkpoints_on_the_validation_recordings(example):
    recs = example.split("train")
    start = load_params(CONFIGS / "paper_best.toml").replace(ear_distance_m=example.ear_distance_m)
    res = gradient_tune(recs[:2], start, "joint", steps=6, eval_every=2, progress=False,
                        validation=recs[2:], patience=1)
    val = Pipeline(start, 16000).evaluate(recs[2:]).objectives["joint"]
    assert res.start_value == pytest.approx(val)
    best = Pipeline(res.best_params, 16000).evaluate(recs[2:]).objectives["joint"]
    assert res.best_value == pytest.approx(best)
    assert res.n_steps <= 6


def test_optimize_gradient_validate_scores_each_recording_with_a_descent_without_it(capsys):
    from torchdoa.tuning.gradient import early_stopping_split

    assert main(["optimize", "--method", "gradient", "--validate", "loo", "--steps", "4",
                 "--eval-every", "2", "--config", str(CONFIGS / "paper_best.toml"), "--objective",
                 "joint", "--json", "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)["validation"]
    recs = load_dataset(example_path()).split("train")
    start = load_params(CONFIGS / "paper_best.toml").replace(ear_distance_m=0.18)
    assert [f[0] for f in report["folds"]] == [r.id for r in recs]
    for k, rec in enumerate(recs):
        train = [i for i in range(len(recs)) if i != k]
        descent, val = early_stopping_split(train)
        res = gradient_tune([recs[i] for i in descent], start, "joint", steps=4, eval_every=2,
                            progress=False, validation=[recs[i] for i in val], patience=4)
        ev = Pipeline(res.best_params, 16000).evaluate([rec]).recordings[0]
        held = report["held_out"]["recordings"][rec.id]
        assert held["f1"] == pytest.approx(ev.f1) and held["mse"] == pytest.approx(ev.mse)


def test_optimize_gradient_validate_without_early_stopping_descends_on_every_training_recording(capsys):
    assert main(["optimize", "--method", "gradient", "--validate", "loo", "--no-early-stopping",
                 "--steps", "2", "--eval-every", "2", "--config", str(CONFIGS / "paper_best.toml"),
                 "--objective", "joint", "--json", "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)["validation"]
    recs = load_dataset(example_path()).split("train")
    start = load_params(CONFIGS / "paper_best.toml").replace(ear_distance_m=0.18)
    assert "no early stopping" in report["selection"]
    res = gradient_tune(recs[1:], start, "joint", steps=2, eval_every=2, progress=False)
    ev = Pipeline(res.best_params, 16000).evaluate(recs[:1]).recordings[0]
    assert report["held_out"]["recordings"][recs[0].id]["f1"] == pytest.approx(ev.f1)
