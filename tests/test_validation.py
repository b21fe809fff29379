"""Cross-validated grid search: thresholds fitted on the training folds, scored on the
held-out fold, against a brute-force loop over folds with the pipeline."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from torchdoa import Params, Pipeline, SearchSpace, load_dataset
from torchdoa.core.pipeline import objectives_of
from torchdoa.dataset import example_path
from torchdoa.tuning.grid import grid_search, threshold_pairs
from torchdoa.tuning.validation import parse_validate


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def floor(objectives, min_f1, rows=None, min_recall=0.0):
    """The joint objective, +inf where the weighted F1 is below ``min_f1`` or the
    weighted recall of ``rows`` (tp / n_speech per recording) below ``min_recall``
    (by hand)."""
    if min_recall > 0:
        recall = sum(r.weight * r.tp / r.n_speech for r in rows) / sum(r.weight for r in rows)
        if recall < min_recall:
            return math.inf
    return math.inf if -objectives["classification"] < min_f1 else objectives["joint"]


def pick(values, pairs, radius=0, steps=(0.5, 1.5)):
    """The pair chosen and its value (by hand): the first minimum of the values, or of
    the means over the pairs within ``radius`` grid steps (``steps``) in low and high."""
    if radius:
        chooser = []
        for lo, hi in pairs:
            near = [values[q] for q, (l2, h2) in enumerate(pairs)
                    if abs(l2 - lo) <= radius * steps[0] + 1e-9
                    and abs(h2 - hi) <= radius * steps[1] + 1e-9]
            chooser.append(sum(near) / len(near))
    else:
        chooser = values
    best = min(range(len(pairs)), key=lambda i: (chooser[i], i))
    return best, values[best] if math.isfinite(chooser[best]) else math.inf


def test_parse_validate():
    assert parse_validate("loo", 3) == [[0], [1], [2]]
    assert parse_validate("kfold:2", 5) == [[0, 2, 4], [1, 3]]
    assert parse_validate("auto", 20) == parse_validate("loo", 20)
    assert parse_validate("auto", 21) == parse_validate("kfold:5", 21)
    assert parse_validate("none", 4) == []
    assert parse_validate("split", 3, ["train", "test", "train"]) == [[1]]
    for bad, n in (("kfold:9", 4), ("kfold:x", 4), ("holdout", 4), ("loo", 1)):
        with pytest.raises(ValueError):
            parse_validate(bad, n)
    with pytest.raises(ValueError, match="both splits"):
        parse_validate("split", 2, ["train", "train"])


def quantile_pairs(speech_ratios, weights, pairs, k):
    """The pairs whose low and high are the first grid values reaching each k-quantile of
    the sigma-weighted distribution of the speech ratios between the lowest low and
    highest high (by hand, from the frames' ratios)."""
    lows = sorted({lo for lo, _ in pairs})
    highs = sorted({hi for _, hi in pairs})

    def share(lo, hi):
        return sum(w * sum(lo < r < hi for r in rs) / len(rs)
                   for rs, w in zip(speech_ratios, weights, strict=True)) / sum(weights)

    total = share(lows[0], highs[-1])
    f_low = [1 - share(lo, highs[-1]) / total for lo in lows]
    g_high = [share(lows[0], hi) / total for hi in highs]
    ok_low = {next((lo for lo, f in zip(lows, f_low, strict=True) if f >= q / k - 1e-9), None)
              for q in range(k)}
    ok_high = {next((hi for hi, g in zip(highs, g_high, strict=True) if g >= q / k - 1e-9), None)
               for q in range(1, k + 1)}
    return [lo in ok_low and hi in ok_high for lo, hi in pairs]


@pytest.mark.parametrize("min_f1, min_recall, smooth, quantiles",
                         [(0.0, 0.0, 0, 0), (0.5, 0.0, 0, 0), (0.0, 0.6, 0, 0), (0.0, 0.0, 1, 0),
                          (0.5, 0.0, 1, 0), (0.0, 0.0, 0, 3)])
def test_grid_cross_validation_equals_a_loop_over_folds(example, min_f1, min_recall, smooth,
                                                        quantiles):
    recs = example.split("all")
    assert len(recs) >= 3
    space = SearchSpace(voice=("srmr", "po"), timing=("phat",), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), low=(1.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    if quantiles:  # finer thresholds, so that quantiles pick among them
        space = dataclasses.replace(space, voice=("srmr",), frame_s=(0.2, 0.2, 0.1),
                                    low=(1.0, 3.0, 0.5), high=(2.0, 8.0, 1.0))
    base = Params(ear_distance_m=example.ear_distance_m)
    folds = parse_validate("loo", len(recs))
    res = grid_search(recs, space, base, dtype=torch.float64, progress=False, folds=folds,
                      min_f1=min_f1, min_recall=min_recall, smooth_pairs=smooth,
                      threshold_quantiles=quantiles)
    pairs = threshold_pairs(space).tolist()
    held = {}
    for vi, v in enumerate(res.voices):
        for fi, f in enumerate(res.frames):
            for si, s in enumerate(res.steps):
                # every recording's result at every pair, by the pipeline
                per_pair = [Pipeline(base.replace(voice=v, frame_s=f, step=s, low=lo, high=hi),
                                     example.sample_rate, torch.float64).evaluate(recs).recordings
                            for lo, hi in pairs]
                speech_ratios = []
                for rec in recs:
                    track = Pipeline(base.replace(voice=v, frame_s=f, step=s),
                                     example.sample_rate, torch.float64).estimate(rec.audio)
                    speech, _ = rec.labels.frames(track.times)
                    speech_ratios.append(track.ratio[speech].tolist())

                def at_quantiles(keep, speech_ratios=speech_ratios):
                    if not quantiles:
                        return [True] * len(pairs)
                    return quantile_pairs([speech_ratios[j] for j in keep],
                                          [recs[j].weight for j in keep], pairs, quantiles)

                chosen, admissible = [], True
                for k in range(len(recs)):
                    train = [[r for j, r in enumerate(rows) if j != k] for rows in per_pair]
                    ok = at_quantiles([j for j in range(len(recs)) if j != k])
                    assert 1 < sum(ok) < len(pairs) or not quantiles
                    values = [floor(objectives_of(t, f), min_f1, t, min_recall) if q else math.inf
                              for t, q in zip(train, ok, strict=True)]
                    best, value = pick(values, pairs, smooth)
                    assert int(res.held_out_pair["joint"][vi, 0, fi, si, k]) == best
                    chosen.append(per_pair[best][k])
                    # A fold with no admissible pair fails the configuration.
                    admissible &= math.isfinite(value)
                ref = objectives_of(chosen, f)["joint"] if admissible else math.inf
                got = float(res.held_out["joint"][vi, 0, fi, si])
                assert math.isinf(got) if math.isinf(ref) else got == pytest.approx(ref, rel=1e-9)
                held[(vi, fi, si)] = ref
                # in-sample, under the same floor
                values = [floor(objectives_of(rows, f), min_f1, rows, min_recall) if q else math.inf
                          for rows, q in zip(per_pair, at_quantiles(range(len(recs))), strict=True)]
                best, value = pick(values, pairs, smooth)
                assert int(res.best_pair["joint"][vi, 0, fi, si]) == best
                assert float(res.best["joint"][vi, 0, fi, si]) == pytest.approx(value, rel=1e-9)
    finite = [k for k, v in held.items() if math.isfinite(v)]
    assert len(finite) >= 2
    v, t, f, s = res.best_index("joint", held_out=True)
    assert held[(v, f, s)] == min(held.values())
    # The recommended configuration's thresholds are refitted on every recording.
    p = res.argbest("joint", held_out=True)
    assert (p.voice, p.frame_s, p.step) == (res.voices[v], res.frames[f], res.steps[s])
    j = int(res.best_pair["joint"][v, t, f, s])
    assert (p.low, p.high) == tuple(round(x, 10) for x in pairs[j])


# Thresholds where the default rule (a recall floor of 0.7, pairs smoothed over 2 grid
# steps) admits 4 of the 16 configurations on the example data: with Table 2's low
# thresholds from 1.0 it admits none, and there is no best to check.
SMALL_SPACE = """[grid]
voice = ["srmr", "po"]
timing = ["phat", "scot"]
frame_s = {min = 0.2, max = 0.3, step = 0.1}
step = {min = 0.5, max = 1.0, step = 0.5}
low = {min = 0.0, max = 0.5, step = 0.25}
high = {min = 2.0, max = 8.0, step = 3.0}
"""


def run_optimize(tmp_path, capsys, *flags):
    import json

    from torchdoa.cli import main

    space = tmp_path / "space.toml"
    space.write_text(SMALL_SPACE)
    assert main(["optimize", "--split", "all", "--method", "grid", "--space", str(space),
                 "--objective", "joint", "--json", "--no-progress", *flags]) == 0
    return json.loads(capsys.readouterr().out)


def test_optimize_validate_reports_held_out_beside_in_sample(example, tmp_path, capsys):
    out = run_optimize(tmp_path, capsys, "--validate", "loo")
    v = out["validation"]
    assert v["scheme"] == "loo" and v["folds"] == [[r.id] for r in example.recordings]
    # Each held-out recording, scored by the pipeline with its fold's thresholds.
    best = out["best"]["params"]
    base = Params(ear_distance_m=example.ear_distance_m)
    results = []
    for rec in example.recordings:
        lo, hi = v["thresholds"][rec.id]
        p = base.replace(voice=best["voice"], timing=best["timing"], frame_s=best["frame_s"],
                         step=best["step"], low=lo, high=hi)
        r = Pipeline(p, example.sample_rate).evaluate([rec]).recordings[0]
        assert v["held_out"]["recordings"][rec.id]["f1"] == pytest.approx(r.f1)
        results.append(r)
    assert v["held_out"]["objectives"]["joint"] == pytest.approx(
        objectives_of(results, best["frame_s"])["joint"])
    assert v["in_sample"]["objectives"]["joint"] == pytest.approx(out["best"]["objective"])


@pytest.mark.parametrize("flags, rule", [((), (0.7, 2)), (("--paper-thresholds",), (0.0, 0)),
                                         (("--min-recall", "0", "--smooth-pairs", "1"), (0.0, 1))])
def test_optimize_validate_none_is_the_in_sample_search(tmp_path, capsys, flags, rule):
    """The grid's default threshold rule is the recall floor 0.7 with pairs smoothed
    over 2 grid steps; --paper-thresholds is Eq. 15 as it is."""
    none = run_optimize(tmp_path, capsys, "--validate", "none", *flags)
    assert "validation" not in none
    assert none["threshold_rule"] == {"min_f1": 0.0, "min_recall": rule[0], "fallback_recall": None,
                                      "smooth_pairs": rule[1], "threshold_quantiles": 0, "smooth_framing": 0}
    res = grid_search(load_dataset(example_path()).split("all"),
                      load_space_text(tmp_path), Params(ear_distance_m=load_dataset(
                          example_path()).ear_distance_m), progress=False,
                      min_recall=rule[0], smooth_pairs=rule[1])
    p = res.argbest("joint")
    assert none["best"]["params"] == {k: getattr(p, k) for k in
                                      ("voice", "timing", "frame_s", "step", "low", "high")}


def load_space_text(tmp_path):
    from torchdoa.config import load_space

    return load_space(tmp_path / "space.toml")


@pytest.mark.parametrize("min_f1", [0.0, 0.6])
def test_nested_cross_validation_equals_a_search_per_outer_fold(example, min_f1):
    """Also under an F1 floor (0.6, which leaves some configurations without an
    admissible pair in some folds): each outer fold's choice has thresholds fitted on its
    training recordings, admissible there (a configuration whose inner folds all fit
    while that fit does not, each inner fold by another pair, cannot be the choice; the
    example has none, so this checks the invariant, not the exclusion itself)."""
    recs = example.split("all")
    space = SearchSpace(voice=("srmr", "po"), timing=("phat", "xcorr"), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), low=(0.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=example.ear_distance_m)
    res = grid_search(recs, space, base, dtype=torch.float64, progress=False,
                      folds=parse_validate("loo", len(recs)), nested=True, min_f1=min_f1)
    nested = res.nested("joint")
    assert nested["failed_folds"] == []
    chosen = []
    for o, rec in enumerate(recs):
        # The search that picks the outer fold's configuration never sees recording o.
        train = [r for j, r in enumerate(recs) if j != o]
        inner = grid_search(train, space, base, dtype=torch.float64, progress=False,
                            folds=parse_validate("loo", len(train)), min_f1=min_f1)
        p = inner.argbest("joint", held_out=True)
        at = inner.best_index("joint", held_out=True)
        assert tuple(nested["choice"][o].tolist()) == at
        # its thresholds are a fit on the fold's training recordings, admissible there
        assert math.isfinite(float(inner.best["joint"][at]))
        low, high = res.pairs[int(nested["pairs"][o])].tolist()
        assert (round(low, 10), round(high, 10)) == (p.low, p.high)
        chosen.append(Pipeline(p, example.sample_rate, torch.float64).evaluate([rec]).recordings[0])
    ref = objectives_of(chosen, 0.2)
    for key in ("joint", "classification", "doa"):
        assert float(nested[key]) == pytest.approx(ref[key], rel=1e-9) or (
            math.isinf(ref[key]) and math.isinf(float(nested[key])))


def test_optimize_nested_scores_each_recording_without_it(example, tmp_path, capsys):
    out = run_optimize(tmp_path, capsys, "--validate", "loo", "--nested")
    n = out["validation"]["nested"]
    base = Params(ear_distance_m=example.ear_distance_m)
    results = []
    for rec in example.recordings:
        c = n["chosen"][rec.id]
        r = Pipeline(base.replace(**c), example.sample_rate).evaluate([rec]).recordings[0]
        assert n["recordings"][rec.id]["f1"] == pytest.approx(r.f1)
        results.append(r)
    ref = objectives_of(results, 0.2)["joint"]
    assert n["objectives"]["joint"] == pytest.approx(ref, rel=1e-4) or math.isinf(ref)


def test_optimize_validate_plots_the_gap(tmp_path, capsys):
    run_optimize(tmp_path, capsys, "--validate", "loo", "--plots", str(tmp_path / "plots"))
    gap = tmp_path / "plots" / "grid_joint_in_sample_vs_held_out.png"
    assert gap.stat().st_size > 10_000


def test_threshold_rule_errors(tmp_path, capsys):
    from torchdoa.cli import main

    assert main(["optimize", "--method", "grid", "--paper-thresholds", "--min-recall", "0.5"]) == 2
    assert "one or the other" in capsys.readouterr().err
    assert main(["optimize", "--method", "tpe", "--smooth-pairs", "2", "--trials", "2"]) == 2
    assert "--smooth-pairs" in capsys.readouterr().err
    assert main(["optimize", "--method", "grid", "--threshold-quantiles", "10",
                 "--smooth-pairs", "1"]) == 2
    assert "--smooth-pairs" in capsys.readouterr().err
    for flags in (["--method", "tpe", "--trials", "2"], ["--method", "grid"]):
        assert main(["optimize", *flags, "--threshold-quantiles", "1"]) == 2
        assert "K >= 2" in capsys.readouterr().err
    assert main(["optimize", "--method", "tpe", "--trials", "2", "--smooth-framing", "1"]) == 2
    assert "--smooth-framing" in capsys.readouterr().err
    assert main(["optimize", "--method", "grid", "--validate", "none", "--smooth-framing", "1"]) == 2
    assert "needs --validate" in capsys.readouterr().err


def test_optimize_threshold_quantiles_reports_its_rule(tmp_path, capsys):
    """--threshold-quantiles without --smooth-pairs: the grid's recall floor stays, the
    smoothing is off, and the JSON names the rule."""
    out = run_optimize(tmp_path, capsys, "--threshold-quantiles", "3", "--validate", "none")
    assert out["threshold_rule"] == {"min_f1": 0.0, "min_recall": 0.7, "fallback_recall": None,
                                     "smooth_pairs": 0, "threshold_quantiles": 3, "smooth_framing": 0}


def test_smooth_objective_is_the_mean_of_the_neighbours_by_hand():
    """Each pair's smoothed value is the mean of the grid pairs within the radius (by
    hand, from the thresholds), +inf where one of them is +inf, over any batch shape."""
    from torchdoa.tuning.validation import pair_neighbours, smooth_objective

    lows, highs = [1.0, 1.5, 2.0, 2.5, 3.0], [2.0, 2.5, 3.0, 3.5, 4.0, 4.5]
    pairs = torch.tensor([(lo, hi) for lo in lows for hi in highs if lo < hi], dtype=torch.float64)
    rng = np.random.default_rng(5)
    values = torch.from_numpy(rng.random((2, 3, pairs.size(0))))
    values[0, 1, 4] = math.inf
    got = smooth_objective(values, pair_neighbours(pairs, 1))
    for b in np.ndindex(2, 3):
        for p, (lo, hi) in enumerate(pairs.tolist()):
            near = [float(values[b][q]) for q, (l2, h2) in enumerate(pairs.tolist())
                    if abs(l2 - lo) <= 0.5 + 1e-9 and abs(h2 - hi) <= 0.5 + 1e-9]
            want, have = sum(near) / len(near), float(got[b][p])
            assert (math.isinf(want) and math.isinf(have)) or have == pytest.approx(want)
    assert torch.isinf(got[0, 1]).sum() > 1 and bool(torch.isfinite(got[1]).all())
    assert smooth_objective(values.float(), pair_neighbours(pairs, 1)).dtype == torch.float32


def test_framing_mean_is_the_mean_of_the_neighbouring_frames_and_steps_by_hand():
    """Each configuration's value is the mean over the (frame, step) cells within the
    radius at the same voice and timing (numpy loop), the edges over the cells that
    exist, +inf where one of them is +inf; trailing dimensions (folds) ride along."""
    from torchdoa.tuning.validation import framing_mean

    rng = np.random.default_rng(3)
    values = rng.random((2, 3, 4, 5, 2))
    values[1, 2, 0, 3, 1] = math.inf
    want = np.empty_like(values)
    for f in range(4):
        for s_ in range(5):
            cells = [(f2, s2) for f2 in range(4) for s2 in range(5)
                     if abs(f2 - f) <= 1 and abs(s2 - s_) <= 1]
            want[:, :, f, s_] = sum(values[:, :, f2, s2] for f2, s2 in cells) / len(cells)
    got = framing_mean(torch.from_numpy(values), 1).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert np.isinf(got[1, 2, :2, 2:5, 1]).all() and np.isfinite(got[1, 2, 2:, :, 1]).all()
    np.testing.assert_array_equal(framing_mean(torch.from_numpy(values), 0).numpy(), values)


def test_smooth_framing_ranks_the_cross_validated_grid_by_the_neighbour_means(example):
    """grid_search(smooth_framing=1): the held-out ranking and each nested fold's pick
    are the argmin of the hand-computed neighbour means of the same search's own
    held-out and inner values; the values reported are the chosen configuration's own."""
    recs = example.split("all")
    space = SearchSpace(voice=("srmr",), timing=("phat", "xcorr"), frame_s=(0.2, 0.4, 0.1),
                        step=(0.5, 1.0, 0.25), low=(1.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=example.ear_distance_m)
    folds = parse_validate("loo", len(recs))
    plain = grid_search(recs, space, base, dtype=torch.float64, progress=False, folds=folds,
                        nested=True)
    smooth = grid_search(recs, space, base, dtype=torch.float64, progress=False, folds=folds,
                         nested=True, smooth_framing=1)
    held = plain.held_out["joint"].numpy()
    torch.testing.assert_close(smooth.held_out["joint"], plain.held_out["joint"])

    def neighbour_mean(arr):
        out = np.empty_like(arr)
        n_f, n_s = arr.shape[2], arr.shape[3]
        for f in range(n_f):
            for s_ in range(n_s):
                cells = [(f2, s2) for f2 in range(n_f) for s2 in range(n_s)
                         if abs(f2 - f) <= 1 and abs(s2 - s_) <= 1]
                out[:, :, f, s_] = sum(arr[:, :, f2, s2] for f2, s2 in cells) / len(cells)
        return out

    want = np.unravel_index(int(np.argmin(neighbour_mean(held))), held.shape)
    assert smooth.best_index("joint", held_out=True) == tuple(int(i) for i in want)
    inner = neighbour_mean(plain.inner["joint"].numpy())
    nested = smooth.nested("joint")
    for o in range(len(folds)):
        cell = np.unravel_index(int(np.argmin(inner[..., o])), held.shape)
        assert tuple(nested["choice"][o].tolist()) == tuple(int(i) for i in cell)
    # The smoothing changes the pick somewhere in this small grid, else the test says little.
    assert (smooth.best_index("joint", held_out=True) != plain.best_index("joint", held_out=True)
            or not torch.equal(nested["choice"], plain.nested("joint")["choice"]))
    with pytest.raises(ValueError, match="folds"):
        grid_search(recs, space, base, progress=False, smooth_framing=1)


def test_a_search_with_no_admissible_configuration_names_none(example, tmp_path, capsys):
    """An F1 floor no threshold pair reaches leaves every configuration at +inf: there is
    no best configuration, and the search says so instead of taking the grid's first."""
    from torchdoa.cli import main

    recs = example.split("all")
    space = SearchSpace(voice=("srmr",), timing=("phat",), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 0.5, 0.5), low=(1.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=example.ear_distance_m)
    res = grid_search(recs, space, base, progress=False, folds=parse_validate("loo", len(recs)),
                      min_f1=1.01)
    assert not bool(torch.isfinite(res.best["joint"]).any())
    for held_out in (False, True):
        assert not res.has_best("joint", held_out)
        with pytest.raises(ValueError, match="no configuration of the grid"):
            res.best_index("joint", held_out=held_out)
    assert res.has_best("joint", False) is False and grid_search(
        recs, space, base, progress=False).has_best("joint")
    space_file = tmp_path / "space.toml"
    space_file.write_text(SMALL_SPACE)
    assert main(["optimize", "--split", "all", "--method", "grid", "--space", str(space_file),
                 "--objective", "joint", "--no-progress", "--min-f1", "1.01"]) == 2
    assert "no configuration of the grid" in capsys.readouterr().err


def test_nested_fold_without_an_admissible_configuration_fails(example):
    """An outer fold whose inner search admits no configuration (every inner value
    +inf, set by hand here on fold 0) has no choice: the nested objectives are +inf and
    the fold is named, where argmin would have taken the first configuration."""
    recs = example.split("all")
    space = SearchSpace(voice=("srmr", "po"), timing=("phat",), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 0.5, 0.5), low=(1.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=example.ear_distance_m)
    res = grid_search(recs, space, base, dtype=torch.float64, progress=False,
                      folds=parse_validate("loo", len(recs)), nested=True)
    ok = res.nested("joint")
    assert ok["failed_folds"] == [] and math.isfinite(float(ok["joint"]))
    res.inner["joint"][..., 0] = math.inf
    bad = res.nested("joint")
    assert bad["failed_folds"] == [0]
    assert all(math.isinf(float(bad[k])) for k in ("joint", "classification", "doa", "joint_reg"))
    # the other folds' choices are those they made before
    assert torch.equal(bad["choice"][1:], ok["choice"][1:])


@pytest.mark.parametrize("min_recall, smooth", [(0.95, 0), (0.8, 2)])
def test_a_fallback_recall_floor_chooses_where_the_floor_admits_nothing(example, min_recall, smooth):
    """``fallback_recall``: the ranking and each nested outer fold are those of the
    search under ``min_recall`` where it admits a configuration, else those of the
    search under the fallback, each run on its own here; 0.95 without smoothing leaves
    one outer fold without a configuration, 0.8 with pairs smoothed over 2 steps every
    fold and the ranking."""
    recs = example.split("all")
    space = SearchSpace(voice=("srmr", "po"), timing=("phat", "scot"), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), low=(0.0, 0.5, 0.25), high=(2.0, 8.0, 3.0))
    base = Params(ear_distance_m=example.ear_distance_m)
    folds = parse_validate("loo", len(recs))
    kw = dict(progress=False, folds=folds, nested=True, smooth_pairs=smooth, dtype=torch.float64)
    strict = grid_search(recs, space, base, min_recall=min_recall, **kw)
    loose = grid_search(recs, space, base, min_recall=0.7, **kw)
    both = grid_search(recs, space, base, min_recall=min_recall, fallback_recall=0.7, **kw)
    failed = strict.nested("joint")["failed_folds"]
    assert failed and len(failed) == (3 if smooth else 1)
    top = strict if strict.has_best("joint", True) else loose
    assert (top is strict) == (smooth == 0)
    assert both.best_index("joint", True) == top.best_index("joint", True)
    assert both.argbest("joint", True) == top.argbest("joint", True)
    assert both.recall_floors["joint"]["ranking"] == (min_recall if top is strict else 0.7)
    n_strict, n_loose, n_both = (r.nested("joint") for r in (strict, loose, both))
    assert n_both["failed_folds"] == []
    for f in range(len(folds)):
        src = n_loose if f in failed else n_strict
        assert torch.equal(n_both["choice"][f], src["choice"][f]) and n_both["pairs"][f] == src["pairs"][f]
    assert both.recall_floors["joint"]["nested"] == [0.7 if f in failed else min_recall
                                                     for f in range(len(folds))]
    # each recording under its fold's choice, by the pipeline
    chosen = [Pipeline(both.params_at("joint", tuple(n_both["choice"][f].tolist()), int(n_both["pairs"][f])),
                       example.sample_rate, torch.float64).evaluate([rec]).recordings[0]
              for f, rec in enumerate(recs)]
    ref = objectives_of(chosen, 0.2)
    for key in ("joint", "classification", "doa"):
        assert float(n_both[key]) == pytest.approx(ref[key], rel=1e-9)
    with pytest.raises(ValueError, match="fallback recall floor"):
        grid_search(recs, space, base, min_recall=0.7, fallback_recall=0.7, **kw)


def test_optimize_fallback_recall_reports_each_folds_floor(example, tmp_path, capsys):
    from torchdoa.cli import main

    out = run_optimize(tmp_path, capsys, "--validate", "loo", "--nested", "--min-recall", "0.95",
                       "--smooth-pairs", "0", "--fallback-recall", "0.7")
    assert out["threshold_rule"]["fallback_recall"] == 0.7
    n = out["validation"]["nested"]
    assert n["no_choice"] == [] and sorted(set(n["recall_floor"].values())) == [0.7, 0.95]
    assert out["validation"]["recall_floor"] == 0.95
    assert main(["optimize", "--method", "grid", "--min-recall", "0.7", "--fallback-recall", "0.8"]) == 2
    assert "--fallback-recall must be" in capsys.readouterr().err
    assert main(["optimize", "--method", "tpe", "--trials", "2", "--fallback-recall", "0.5"]) == 2
    assert "--fallback-recall" in capsys.readouterr().err


def test_training_only_recordings_join_every_fit_and_are_never_held_out(example):
    """grid_search(extra=k): the last k recordings are in the ranking's, every fold's and
    every nested inner fold's training and never held out. Each outer fold's nested
    choice equals a cross-validated search on its training recordings plus the extras
    with folds that hold out only the former (the extras: the example's recordings
    again, renamed and weighted 2)."""
    recs = example.split("all")
    extras = [dataclasses.replace(r, id=r.id + "x", weight=2.0) for r in recs]
    space = SearchSpace(voice=("srmr", "po"), timing=("phat", "xcorr"), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), low=(0.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=example.ear_distance_m)
    folds = parse_validate("loo", len(recs))
    res = grid_search(recs + extras, space, base, dtype=torch.float64, progress=False,
                      folds=folds, nested=True, extra=len(extras))
    without = grid_search(recs, space, base, dtype=torch.float64, progress=False, folds=folds)
    assert not torch.equal(res.held_out["joint"], without.held_out["joint"])  # the extras count
    nested = res.nested("joint")
    assert nested["recordings"].tolist() == list(range(len(recs)))
    chosen = []
    for o, rec in enumerate(recs):
        train = [r for j, r in enumerate(recs) if j != o]
        inner = grid_search(train + extras, space, base, dtype=torch.float64, progress=False,
                            folds=[[j] for j in range(len(train))])
        # every configuration's inner value, not only the choice: the inner folds hold out
        # the fold's own recordings alone
        ref_inner = torch.where(torch.isfinite(inner.best["joint"]), inner.held_out["joint"],
                                torch.full_like(inner.held_out["joint"], math.inf))
        torch.testing.assert_close(res.inner["joint"][..., o], ref_inner, rtol=1e-9, atol=0)
        at = inner.best_index("joint", held_out=True)
        assert tuple(nested["choice"][o].tolist()) == at
        p = inner.argbest("joint", held_out=True)  # thresholds fitted on train + extras
        low, high = res.pairs[int(nested["pairs"][o])].tolist()
        assert (round(low, 10), round(high, 10)) == (p.low, p.high)
        chosen.append(Pipeline(p, example.sample_rate, torch.float64).evaluate([rec]).recordings[0])
    ref = objectives_of(chosen, 0.2)
    for key in ("joint", "classification", "doa"):
        assert float(nested[key]) == pytest.approx(ref[key], rel=1e-9)
    with pytest.raises(ValueError, match="training-only"):
        grid_search(recs + extras, space, base, progress=False, folds=[[0], [len(recs)]],
                    extra=len(extras))


def test_optimize_train_extra_trains_every_fold_and_scores_none_of_them(example, tmp_path, capsys):
    from torchdoa.cli import main
    from torchdoa.io.config import load_space

    out = run_optimize(tmp_path, capsys, "--validate", "loo", "--train-extra", str(example_path()))
    v = out["validation"]
    ids = [r.id for r in example.recordings]
    assert v["train_extra"] == ids and v["folds"] == [[i] for i in ids]
    assert set(v["held_out"]["recordings"]) == set(ids)
    recs = example.split("all")
    res = grid_search(recs + recs, load_space(tmp_path / "space.toml"),
                      Params(ear_distance_m=example.ear_distance_m), progress=False,
                      folds=parse_validate("loo", len(recs)), min_recall=0.7, smooth_pairs=2,
                      extra=len(recs), one_se=True)
    p = res.argbest("joint", held_out=True)
    assert {k: out["best"]["params"][k] for k in ("voice", "timing", "frame_s", "step", "low", "high")} == {
        k: getattr(p, k) for k in ("voice", "timing", "frame_s", "step", "low", "high")}
    assert main(["optimize", "--method", "tpe", "--trials", "2", "--train-extra", str(example_path()),
                 "--json", "--no-progress"]) == 2
    assert "--train-extra works with --method grid and track" in capsys.readouterr().err


def test_weighted_standard_error_and_the_one_se_rule_by_hand():
    from torchdoa.tuning.validation import one_se_choice, weighted_standard_error

    x = np.array([0.2, 0.5, 0.9, 1.4])
    # equal weights: the sample standard deviation over sqrt(n)
    got = weighted_standard_error(torch.tensor(x), torch.ones(4))
    assert float(got) == pytest.approx(np.std(x, ddof=1) / math.sqrt(4), rel=1e-12)
    # w = (1, 1, 2), x = (1, 3, 5): mean 3.5, sum w^2 (x - m)^2 = 6.25 + 0.25 + 9 = 15.5,
    # times 3 / 2 = 23.25; sqrt / sum w = 4.82183 / 4
    got = weighted_standard_error(torch.tensor([1.0, 3.0, 5.0]), torch.tensor([1.0, 1.0, 2.0]))
    assert float(got) == pytest.approx(math.sqrt(23.25) / 4, rel=1e-12)
    assert math.isinf(float(weighted_standard_error(torch.tensor([1.0, math.inf]), torch.ones(2))))
    assert float(weighted_standard_error(torch.tensor([2.0]), torch.ones(1))) == 0.0

    # best 0.30 (se 0.05): 0.32 and 0.35 are within one standard error, 0.36 is not;
    # of those the highest F1 (0.8, the first of two) wins; +inf never does.
    values = torch.tensor([0.32, 0.30, 0.35, 0.36, math.inf, 0.35], dtype=torch.float64)
    se = torch.tensor([0.5, 0.05, 0.5, 0.5, 0.0, 0.5], dtype=torch.float64)
    f1 = torch.tensor([0.7, 0.6, 0.8, 0.95, 1.0, 0.8], dtype=torch.float64)
    assert int(one_se_choice(values, se, f1)) == 2
    # batched over folds (C, folds); a fold with nothing admissible keeps the argmin
    v2 = torch.stack([values, torch.full_like(values, math.inf)], 1)
    got = one_se_choice(v2, torch.stack([se, se], 1), torch.stack([f1, f1], 1))
    assert got.tolist() == [2, 0]
    # with no spread the rule is the argmin, but for a tie on the value
    assert int(one_se_choice(values, torch.zeros_like(se), f1)) == 1


def test_one_se_ranks_the_cross_validated_grid_by_hand(example):
    """grid_search(one_se=True): the held-out ranking is the one-standard-error rule over
    each configuration's held-out recordings, evaluated by the pipeline at the
    thresholds its folds fitted (the standard error and F1 by numpy); each nested outer
    fold's choice is that of the same rule searched on its training recordings alone."""
    recs = example.split("all")
    space = SearchSpace(voice=("srmr", "po"), timing=("phat", "xcorr"), frame_s=(0.2, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), low=(0.0, 2.0, 0.5), high=(2.0, 5.0, 1.5))
    base = Params(ear_distance_m=example.ear_distance_m)
    folds = parse_validate("loo", len(recs))
    plain = grid_search(recs, space, base, dtype=torch.float64, progress=False, folds=folds,
                        nested=True)
    res = grid_search(recs, space, base, dtype=torch.float64, progress=False, folds=folds,
                      nested=True, one_se=True)
    torch.testing.assert_close(res.held_out["joint"], plain.held_out["joint"])
    w = np.array([r.weight for r in recs])
    pairs = threshold_pairs(space).tolist()
    cells, values, ses, f1s = [], [], [], []
    for vi, v in enumerate(res.voices):
        for ti, t in enumerate(res.timings):
            for fi, f in enumerate(res.frames):
                for si, s in enumerate(res.steps):
                    at = (vi, ti, fi, si)
                    rows = []
                    for k, rec in enumerate(recs):
                        lo, hi = pairs[int(res.held_out_pair["joint"][at + (k,)])]
                        p = base.replace(voice=v, timing=t, frame_s=f, step=s, low=lo, high=hi)
                        rows.append(Pipeline(p, example.sample_rate, torch.float64)
                                    .evaluate([rec]).recordings[0])
                    x = np.array([r.mse / r.f1 if r.f1 > 0 else math.inf for r in rows])
                    value = float(res.held_out["joint"][at])
                    if math.isfinite(value):
                        assert value == pytest.approx(float((w * x).sum() / w.sum()), rel=1e-9)
                    m = (w * x).sum() / w.sum()
                    se = math.sqrt(len(x) / (len(x) - 1) * (w ** 2 * (x - m) ** 2).sum()) / w.sum()
                    cells.append(at)
                    values.append(float(res._ranking("joint", True)[at]))
                    ses.append(se)
                    f1s.append(float((w * np.array([r.f1 for r in rows])).sum() / w.sum()))
    best = int(np.argmin(values))
    near = [i for i in range(len(cells)) if values[i] <= values[best] + ses[best] + 1e-12]
    chosen = max(near, key=lambda i: (f1s[i], -i))
    want = cells[chosen]
    assert res.best_index("joint", held_out=True) == want
    summary = res.one_se_summary("joint")
    assert res.within_one_se("joint") == [cells[i] for i in near]  # cells are in C order
    assert res.best_held_out_index("joint") == cells[best]
    assert summary["within"] == len(near)
    assert summary["best_value"] == pytest.approx(values[best], rel=1e-12)
    assert summary["standard_error"] == pytest.approx(ses[best], rel=1e-9)
    assert (summary["chosen_value"], summary["chosen_f1"]) == pytest.approx((values[chosen], f1s[chosen]),
                                                                            rel=1e-9)
    nested = res.nested("joint")
    for o in range(len(recs)):
        train = [r for j, r in enumerate(recs) if j != o]
        inner = grid_search(train, space, base, dtype=torch.float64, progress=False,
                            folds=parse_validate("loo", len(train)), one_se=True)
        assert tuple(nested["choice"][o].tolist()) == inner.best_index("joint", held_out=True)
    # The rule changes a choice somewhere in this small grid, else the test says little.
    assert (res.best_index("joint", held_out=True) != plain.best_index("joint", held_out=True)
            or not torch.equal(nested["choice"], plain.nested("joint")["choice"]))
    with pytest.raises(ValueError, match="folds"):
        grid_search(recs, space, base, progress=False, one_se=True)


@pytest.mark.parametrize("flags, one_se", [((), True), (("--rank", "one-se"), True),
                                           (("--rank", "best"), False)])
def test_optimize_rank_chooses_by_its_rule(example, tmp_path, capsys, flags, one_se):
    """optimize --rank (default one-se under cross-validation): the configuration
    grid_search's rule ranks first under the same threshold rule (the grid's default),
    and the rule in the JSON; one-se refused without folds."""
    from torchdoa.cli import main
    from torchdoa.tuning.validation import ROBUST_MIN_RECALL, ROBUST_SMOOTH_PAIRS

    out = run_optimize(tmp_path, capsys, "--validate", "loo", *flags)
    assert out["threshold_rule"]["rank"] == ("one-se" if one_se else "best")
    assert out["validation"].get("ranking") == ("one_se" if one_se else None)
    if one_se:  # the rule's own figures: the choice within one standard error, its F1 the top
        r = out["validation"]["one_se"]
        assert r["within"] >= 1 and r["chosen_f1"] >= r["best_f1"]
        assert r["best_value"] <= r["chosen_value"] <= r["best_value"] + r["standard_error"]
    res = grid_search(example.split("all"), load_space_text(tmp_path),
                      Params(ear_distance_m=example.ear_distance_m), progress=False,
                      folds=parse_validate("loo", len(example.recordings)),
                      min_recall=ROBUST_MIN_RECALL, smooth_pairs=ROBUST_SMOOTH_PAIRS, one_se=one_se)
    p = res.argbest("joint", held_out=True)
    got = out["best"]["params"]
    assert (got["voice"], got["timing"]) == (p.voice, p.timing)
    assert (got["frame_s"], got["step"]) == pytest.approx((p.frame_s, p.step))
    assert main(["optimize", "--method", "grid", "--validate", "none", "--rank", "one-se"]) == 2
    assert "--rank one-se" in capsys.readouterr().err
    assert main(["optimize", "--method", "tpe", "--trials", "2", "--rank", "one-se"]) == 2
    assert "--rank one-se" in capsys.readouterr().err
