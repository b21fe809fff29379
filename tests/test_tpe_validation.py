"""TPE over the methods' options and cross-validated TPE: every trial's value against
an independent computation from the pipeline's tracks."""
import math

import numpy as np
import pytest
import torch
from conftest import assert_trials_equal_pipeline

from torchdoa.core.pipeline import Pipeline
from torchdoa.functional.metrics import angular_error
from torchdoa.io.config import Params, SearchSpace, load_space
from torchdoa.io.dataset import example_path, load_dataset
from torchdoa.tuning.tpe import tpe_search


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_options_are_drawn_for_the_methods_that_take_them(example, tmp_path):
    recs = example.split("train")
    space = SearchSpace(voice=("po",), timing=("phat", "whitened_gcc"), frame_s=(0.3, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), options=(("noise_tc_s", 0.5, 5.0, True),
                                                       ("whiten_loading", 0.01, 0.5, True)))
    base = Params(ear_distance_m=example.ear_distance_m)
    res = tpe_search(recs, "joint", space, base, n_trials=10, seed=1,
                     storage=str(tmp_path / "o.journal"), progress=False)
    whitened = [t for t in res.trials if t.params["timing"] == "whitened_gcc"]
    plain = [t for t in res.trials if t.params["timing"] == "phat"]
    assert whitened and plain
    assert all("noise_tc_s" not in t.params for t in plain)
    assert len({t.params["noise_tc_s"] for t in whitened}) == len(whitened)
    assert assert_trials_equal_pipeline(recs, res.trials, base, rel=1e-4) > 0
    if res.best_params.timing == "whitened_gcc":
        best = min(whitened, key=lambda t: t.value)
        assert res.best_params.noise_tc_s == best.params["noise_tc_s"]


def test_search_options_from_toml(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[grid]\ntiming = ["whitened_gcc"]\n'
                    '[tpe.options]\nnoise_tc_s = {min = 0.5, max = 8.0, log = true}\n')
    assert load_space(path).options == (("noise_tc_s", 0.5, 8.0, True),)
    path.write_text('[tpe.options]\nno_such = {min = 0.5, max = 8.0}\n')
    with pytest.raises(ValueError, match="no_such"):
        load_space(path)
    path.write_text('[tpe.options]\nnoise_tc_s = {min = 0.0, max = 8.0, log = true}\n')
    with pytest.raises(ValueError, match="min > 0"):
        load_space(path)


def _joint(f1, mse, w):
    if any(f == 0 or not math.isfinite(m) for f, m in zip(f1, mse, strict=True)):
        return math.inf
    return sum(wi * m / f for wi, f, m in zip(w, f1, mse, strict=True)) / sum(w)


def _scores(track, rec, lo, hi):
    """F1 and MSE of one recording at ``lo < r < hi``, from its track and labels."""
    good = ((track.ratio > lo) & (track.ratio < hi)).numpy()
    speech, truth = rec.labels.frames(track.times)
    speech = speech.numpy()
    err = angular_error(track.azimuth.double(), truth)[0].numpy()
    tp = int((good & speech).sum())
    f1 = 2 * tp / (good.sum() + speech.sum()) if good.sum() + speech.sum() else 0.0
    mse = float((err[good & speech] ** 2).mean()) if tp else math.inf
    return f1, mse


def test_cross_validated_trials_are_held_out(example, tmp_path):
    recs = example.split("train")
    space = SearchSpace(voice=("srmr",), timing=("phat", "scot"), frame_s=(0.3, 0.4, 0.1),
                        step=(0.5, 1.0, 0.5), low=(1.0, 3.0, 0.5), high=(3.0, 8.0, 1.0))
    base = Params(ear_distance_m=example.ear_distance_m)
    folds = [[0], [1], [2]]
    res = tpe_search(recs, "joint", space, base, n_trials=6, seed=0,
                     storage=str(tmp_path / "cv.journal"), progress=False, folds=folds)
    pairs = [(lo, hi) for lo in space.grid("low") for hi in space.grid("high") if lo < hi]
    w = [r.weight for r in recs]
    n_checked = 0
    for t in res.trials:
        p = base.replace(voice=t.params["voice"], timing=t.params["timing"],
                         frame_s=round(t.params["frame_s"], 10), step=round(t.params["step"], 10))
        tracks = [Pipeline(p, r.sample_rate).estimate(r.audio) for r in recs]
        table = np.array([[_scores(tr, r, lo, hi) for lo, hi in pairs]
                          for tr, r in zip(tracks, recs, strict=True)])  # (R, P, 2)

        def fit(train, table=table):
            values = [_joint(table[train, k, 0], table[train, k, 1], [w[i] for i in train])
                      for k in range(len(pairs))]
            return int(np.argmin(values)), min(values)  # the first of equal values

        fits = [fit([i for i in range(3) if i != h]) for h in range(3)]
        picks = [k for k, _ in fits]
        held = _joint([table[h, picks[h], 0] for h in range(3)],
                      [table[h, picks[h], 1] for h in range(3)], w)
        if not all(math.isfinite(v) for _, v in fits) or not math.isfinite(fit([0, 1, 2])[1]):
            held = math.inf  # a fold (or the whole set) with no admissible pair
        assert t.value == pytest.approx(held, rel=1e-6), t.params
        if math.isfinite(held):
            n_checked += 1
            assert (t.user_attrs["low"], t.user_attrs["high"]) == pytest.approx(pairs[fit([0, 1, 2])[0]])
        if t.value == res.best_value and math.isfinite(held):
            assert res.fold_thresholds == [pytest.approx(pairs[k]) for k in picks]
    assert n_checked >= 2
    assert res.best_params.low == min((t for t in res.trials), key=lambda t: t.value).user_attrs["low"]
    torch.testing.assert_close(torch.tensor(res.best_value), torch.tensor(min(t.value for t in res.trials)))


def test_optimize_tpe_validate_and_nested(example, tmp_path, capsys):
    """The CLI's report: each held-out recording scored by the pipeline with its fold's
    thresholds; nested: with what a TPE on the other recordings alone chose."""
    import json

    from torchdoa.apps.cli import main

    space = tmp_path / "space.toml"
    space.write_text('[grid]\nvoice = ["srmr"]\ntiming = ["phat", "whitened_gcc"]\n'
                     'frame_s = {min = 0.3, max = 0.4, step = 0.1}\n'
                     'step = {min = 0.5, max = 1.0, step = 0.5}\n'
                     'low = {min = 0.2, max = 2.0, step = 0.3}\n'
                     'high = {min = 2.0, max = 14.0, step = 2.0}\n'
                     '[tpe.options]\nnoise_tc_s = {min = 0.5, max = 5.0, log = true}\n')
    assert main(["optimize", str(example_path()), "--method", "tpe", "--trials", "4",
                 "--space", str(space), "--objective", "joint", "--validate", "loo",
                 "--nested", "--storage", str(tmp_path / "s.journal"), "--json",
                 "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    v = out["validation"]
    best = out["best"]["params"]
    assert v["scheme"] == "loo" and "optimistic" in v["selection"]
    # A cross-validated tpe fits and chooses by the grid's default rule.
    assert out["threshold_rule"] == {"min_f1": 0.0, "min_recall": 0.7, "smooth_pairs": 2,
                                     "rank": "one-se"}
    assert v["ranking"] == "one_se" and v["one_se"]["within"] >= 1
    base = Params(ear_distance_m=example.ear_distance_m)
    for rec in example.recordings:
        lo, hi = v["thresholds"][rec.id]
        p = base.replace(**dict(best, low=lo, high=hi))
        r = Pipeline(p, example.sample_rate).evaluate([rec]).recordings[0]
        assert v["held_out"]["recordings"][rec.id]["f1"] == pytest.approx(r.f1)
        c = v["nested"]["chosen"][rec.id]
        q = base.replace(**c)
        n = Pipeline(q, example.sample_rate).evaluate([rec]).recordings[0]
        assert v["nested"]["recordings"][rec.id]["f1"] == pytest.approx(n.f1)
        if c["timing"] == "whitened_gcc":
            assert "noise_tc_s" in c


def test_cross_validated_tpe_fits_by_the_grids_rule_and_chooses_by_one_se(example, tmp_path):
    """Under the grid's default rule (recall floor, pairs by their neighbours' mean) every
    trial's held-out value is the grid's for its configuration; the chosen trial is the
    one-standard-error rule's among the trials, applied here by hand to the grid's
    standard errors and F1 (both checked against numpy and the pipeline in
    test_validation.py); a rule that took the best trial fails it."""
    from torchdoa.tuning.grid import grid_search

    recs = example.split("train")
    space = SearchSpace(voice=("srmr", "po"), timing=("phat", "xcorr"), frame_s=(0.2, 0.4, 0.1),
                        step=(0.5, 1.0, 0.5), low=(0.2, 2.0, 0.3), high=(2.0, 14.0, 2.0))
    base = Params(ear_distance_m=example.ear_distance_m)
    folds = [[0], [1], [2]]
    rule = dict(min_recall=0.6, smooth_pairs=1)
    res = tpe_search(recs, "joint_reg", space, base, n_trials=16, seed=1,
                     storage=str(tmp_path / "cv.journal"), progress=False, folds=folds,
                     one_se=True, **rule)
    grid = grid_search(recs, space, base, progress=False, folds=folds, **rule)

    def index(t):
        p = t.params
        return (grid.voices.index(p["voice"]), grid.timings.index(p["timing"]),
                [round(f, 6) for f in grid.frames].index(round(p["frame_s"], 6)),
                [round(s, 6) for s in grid.steps].index(round(p["step"], 6)))

    values, se, f1 = [], [], []
    for t in res.trials:
        i = index(t)
        held = float(grid.held_out["joint_reg"][i])
        assert t.value == pytest.approx(held, rel=1e-9) or (math.isinf(t.value) and math.isinf(held))
        values.append(t.value)
        se.append(float(grid.held_out_se["joint_reg"][i]))
        f1.append(float(grid.held_out_f1["joint_reg"][i]))
    best = int(np.argmin(values))
    near = [k for k, v in enumerate(values) if math.isfinite(v) and v <= values[best] + se[best]]
    chosen = max(near, key=lambda k: (f1[k], -k))  # the highest F1, the first of equal ones
    t = res.trials[chosen]
    assert (res.best_params.voice, res.best_params.timing) == (t.params["voice"], t.params["timing"])
    assert res.best_params.frame_s == pytest.approx(t.params["frame_s"])
    assert res.best_value == t.value
    assert res.one_se["within"] == len(near) and res.one_se["chosen_f1"] == pytest.approx(f1[chosen])
    assert res.one_se["best_value"] == pytest.approx(values[best])
    # The chosen thresholds are the grid's in-sample pair for that configuration, under the rule.
    ref = grid.params_at("joint_reg", index(t))
    assert (res.best_params.low, res.best_params.high) == pytest.approx((ref.low, ref.high))
    # The rule moved the choice off the best trial here (else the check says little).
    assert f1[chosen] > f1[best]
    with pytest.raises(ValueError, match="folds"):
        tpe_search(recs, "joint_reg", space, base, n_trials=1, progress=False, one_se=True,
                   storage=str(tmp_path / "x.journal"))
