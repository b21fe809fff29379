"""The confidence of each estimate (the track's and the stream's last column) and the
``confidence`` selector that gates on it, through estimate, grid, TPE and streaming."""
import math

import numpy as np
import pytest
import torch
from conftest import (
    assert_grid_equals_pipeline,
    assert_stream_rows_equal_estimate,
    assert_trials_equal_pipeline,
)
from test_itd import numpy_peak_ratio

from torchdoa import Params, Pipeline, SearchSpace, load_dataset
from torchdoa.dataset import example_path
from torchdoa.framing import frame_signal
from torchdoa.itd import gcc
from torchdoa.tuning.tpe import tpe_search


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


@pytest.mark.parametrize("timing", ["phat", "scot", "xcorr"])
def test_track_confidence_is_the_peak_ratio_of_its_correlation(example, timing):
    rec = example.recordings[0]
    p = Params(timing=timing, frame_s=0.2, step=0.5)
    pipe = Pipeline(p, rec.sample_rate, torch.float64)
    track = pipe.estimate(rec.audio)
    frames = frame_signal(rec.audio.double(), pipe.frame_length, pipe.hop)
    if timing == "xcorr":
        # Eq. 2 by numpy: sum_n l[n] r[n + k] at lags -K..K
        n = pipe.frame_length
        corr = np.array([[np.sum(f[0][max(0, -k):n - max(0, k)] * f[1][max(0, k):n - max(0, -k)])
                          for k in range(-pipe.max_lag, pipe.max_lag + 1)]
                         for f in frames.numpy()])
    else:
        corr = gcc(frames, pipe.max_lag, timing).numpy()
    ref = [numpy_peak_ratio(c) for c in corr]
    np.testing.assert_allclose(track.confidence.numpy(), ref, rtol=1e-9)
    assert 1.0 <= float(track.confidence.min()) and float(track.confidence.max()) <= 100.0


@pytest.mark.parametrize("timing", ["phat", "scot"])
def test_confidence_selector_reads_the_tracks_confidence(example, timing):
    rec = example.recordings[1]
    p = Params(voice="confidence", timing=timing, confidence_timing=timing, low=3.0, high=100.0)
    track = Pipeline(p, rec.sample_rate, torch.float64).estimate(rec.audio)
    torch.testing.assert_close(track.ratio, track.confidence, rtol=0, atol=0)
    assert track.good.tolist() == [3.0 < c < 100.0 for c in track.confidence.tolist()]
    assert 0 < int(track.good.sum()) < len(track)


def test_confidence_option_is_checked():
    with pytest.raises(ValueError, match="confidence_timing must be one of"):
        Params(confidence_timing="music")


def test_grid_and_tpe_with_the_confidence_selector(example, tmp_path):
    recs = example.split("train")
    space = SearchSpace(voice=("confidence", "srmr"), timing=("phat", "xcorr"),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(1.5, 4.5, 1.5), high=(6.0, 100.0, 47.0))
    base = Params(ear_distance_m=example.ear_distance_m)
    assert assert_grid_equals_pipeline(recs, space, base) > 20
    tpe = tpe_search(recs, "joint", SearchSpace(voice=("confidence",), timing=("phat",)), base,
                     n_trials=10, seed=0, storage=str(tmp_path / "c.journal"), progress=False)
    # float32 features in blocks of another size: agreement to float32 precision
    assert assert_trials_equal_pipeline(recs, tpe.trials, base, rel=1e-4) > 0


def test_stream_rows_carry_the_confidence(example):
    rec = example.recordings[2]
    p = Params(voice="confidence", frame_s=0.2, step=0.5, low=2.0, high=100.0)
    assert_stream_rows_equal_estimate(p, rec.audio.float(), rec.sample_rate)


def test_confidence_report_bins_each_fold_by_the_other_recordings(example):
    from torchdoa.experiments.confidence import confidence_report, speech_errors

    recs = example.recordings
    p = Params(ear_distance_m=example.ear_distance_m)
    report = confidence_report(recs, p, bins=4, keep=(1.0, 0.5))
    per = {r.id: [t.numpy() for t in speech_errors(r, p)] for r in recs}
    errs = [[] for _ in range(4)]
    kept_half, all_err = [], []
    for rec in recs:
        conf, err, _ = per[rec.id]
        train = np.concatenate([per[r.id][0] for r in recs if r.id != rec.id])
        edges = np.quantile(train, [0.25, 0.5, 0.75])
        which = np.digitize(conf, edges)
        for b in range(4):
            errs[b].append(err[which == b])
        kept_half.append(err[conf > np.quantile(train, 0.5)])
        all_err.append(err)
    for b, row in enumerate(report.deciles):
        e = np.concatenate(errs[b])
        assert row.n_frames == len(e)
        assert row.mae_deg == pytest.approx(e.mean(), rel=1e-9)
        assert row.rmse_deg == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-9)
    assert report.gates[0].n_frames == sum(len(e) for e in all_err)
    half = np.concatenate(kept_half)
    assert report.gates[1].n_frames == len(half)
    assert report.gates[1].rmse_deg == pytest.approx(np.sqrt(np.mean(half ** 2)), rel=1e-9)
    assert set(report.per_recording) == {r.id for r in recs}


def test_confidence_cli(tmp_path, capsys):
    import json

    from torchdoa.cli import main

    assert main(["confidence", "--split", "all", "--json", "--plot", str(tmp_path / "c.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["deciles"]) == 10 and [g["label"] for g in out["gates"]][0] == "keep 100%"
    assert sum(d["n_frames"] for d in out["deciles"]) == out["gates"][0]["n_frames"] > 100
    assert (tmp_path / "c.png").stat().st_size > 10_000


@pytest.mark.parametrize("inner", ["srmr", "learned"])
def test_gated_selector_is_its_selector_where_the_confidence_is_clear(example, inner):
    rec = example.recordings[0]
    p = Params(voice=inner, min_confidence=2.5, **({"low": 0.5, "high": 2.0} if inner == "learned"
                                                   else {}))
    plain = Pipeline(p, rec.sample_rate, torch.float64).estimate(rec.audio)
    gated = Pipeline(p.replace(voice=f"{inner}+confidence"), rec.sample_rate,
                     torch.float64).estimate(rec.audio)
    ref = torch.where(plain.confidence > 2.5, plain.ratio, torch.zeros_like(plain.ratio))
    torch.testing.assert_close(gated.ratio, ref, rtol=1e-12, atol=0)
    assert 0 < int(gated.good.sum()) < int(plain.good.sum())
    with pytest.raises(ValueError, match="min_confidence"):
        Params(min_confidence=0.5)


def test_grid_with_a_gated_selector(example):
    space = SearchSpace(voice=("srmr+confidence",), timing=("phat", "scot"),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(1.0, 2.0, 0.5), high=(4.0, 7.0, 3.0))
    base = Params(ear_distance_m=example.ear_distance_m, min_confidence=1.5)
    assert assert_grid_equals_pipeline(example.split("train"), space, base) > 10


@pytest.mark.parametrize("voice", ["srmr+confidence", "learned+confidence"])
def test_stream_rows_of_a_gated_selector(example, voice):
    rec = example.recordings[2]
    p = Params(voice=voice, frame_s=0.2, step=0.5, low=0.5 if "learned" in voice else 1.5,
               high=2.0 if "learned" in voice else 7.0)
    assert_stream_rows_equal_estimate(p, rec.audio.float(), rec.sample_rate)


def test_compare_gates_each_folds_own_model(example):
    """compare's learned+confidence uses the fold's model, never the packaged one: its
    ratios equal the pipeline's with that model."""
    from torchdoa.experiments.compare import _fold_ratios
    from torchdoa.selector import FrameSelector
    from torchdoa.tuning.selector_training import recording_selector_frames

    recs = example.recordings
    p = Params(voice="learned+confidence", frame_s=0.2, step=0.5, low=0.5, high=2.0)
    torch.manual_seed(0)
    models = {(i, i): FrameSelector() for i in range(len(recs))}
    base = [recording_selector_frames(r, p) for r in recs]
    got = _fold_ratios("learned+confidence", p, recs, base, models, nested=False)
    for i in range(len(recs)):
        for j, rec in enumerate(recs):
            ref = Pipeline(p, rec.sample_rate, selector=models[(i, i)]).estimate(rec.audio).ratio
            torch.testing.assert_close(got[i][j].float(), ref, rtol=1e-5, atol=1e-6)


def test_compare_weightings_scores_each_recording_held_out(example):
    from torchdoa.experiments.compare import compare_selectors, compare_weightings
    from torchdoa.tuning.thresholds import held_out_thresholds

    recs = example.recordings
    base = Params(ear_distance_m=example.ear_distance_m, step=0.5)
    rows = compare_weightings(recs, base, ["phat", "scot"], [0.2])
    # The phat row is compare_selectors' srmr row at the same framing.
    ref = [r for r in compare_selectors(recs, base.replace(timing="phat"), ["srmr"], [0.2],
                                        reference=False) if r.selector == "srmr"][0]
    assert (rows[0].f1, rows[0].mse) == pytest.approx((ref.f1, ref.mse), rel=1e-9)
    # Each recording's MAE: its good speech frames under the thresholds fitted without it.
    for row in rows:
        p = base.replace(timing=row.weighting, frame_s=0.2)
        for rec, (low, high) in zip(recs, held_out_thresholds(recs, p), strict=True):
            track = Pipeline(p.replace(low=low, high=high), rec.sample_rate).estimate(rec.audio)
            speech, truth = rec.labels.frames(track.times)
            kept = track.good & speech
            err = np.degrees((track.azimuth.double()[kept] - truth[kept]).abs().numpy())
            expected = float(err.mean()) if err.size else math.inf  # no frame kept: no MAE
            assert row.mae_by_recording[rec.id] == pytest.approx(expected, rel=1e-4)
        assert sum(math.isfinite(v) for v in row.mae_by_recording.values()) >= 2
        assert 0 < row.compute_median_ms <= row.compute_p99_ms
    # Each row against phat's, per recording: the difference of the two MAEs above, its
    # interval around it; none for phat itself.
    assert rows[0].mae_difference_by_recording == {}
    for rec in recs:
        diff, low, high = rows[1].mae_difference_by_recording[rec.id]
        mae_scot, mae_phat = rows[1].mae_by_recording[rec.id], rows[0].mae_by_recording[rec.id]
        if math.isfinite(mae_scot) and math.isfinite(mae_phat):
            assert diff == pytest.approx(mae_scot - mae_phat, rel=1e-6)
            assert low <= diff <= high
    with pytest.raises(ValueError, match="model"):
        compare_weightings(recs, base.replace(voice="learned"), ["phat"], [0.2])


def test_compare_weightings_cli(capsys, tmp_path):
    import json

    from torchdoa.cli import main

    assert main(["compare", "--weightings", "phat,cc", "--frames", "0.2", "--step", "0.5",
                 "--json", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["selector"] == "srmr" and [r["weighting"] for r in out["rows"]] == ["phat", "cc"]
    assert set(out["rows"][0]["mae_by_recording"]) == {"r01", "r03", "r05"}
    assert set(out["rows"][1]["mae_difference_by_recording"]) == {"r01", "r03", "r05"}
    assert main(["compare", "--weightings", "phat,cc", "--frames", "0.2", "--step", "0.5",
                 "--no-progress", "--plot", str(tmp_path / "d.png")]) == 0
    assert "MAE minus phat's" in capsys.readouterr().out
    assert (tmp_path / "d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # no baseline among the weightings: no differences to draw, said before any work
    assert main(["compare", "--weightings", "cc", "--frames", "0.2", "--step", "0.5",
                 "--no-progress", "--plot", str(tmp_path / "e.png")]) == 2
    assert "give phat among the weightings" in capsys.readouterr().err


@pytest.mark.parametrize("timing", ["scot", "xcorr"])
def test_own_gate_reads_the_timings_own_peak_ratio(example, timing):
    """confidence_timing "own": the gate is the timing's own correlation's peak ratio
    (numpy), not PHAT's."""
    rec = example.recordings[0]
    p = Params(voice="srmr+confidence", timing=timing, frame_s=0.2, step=0.5,
               confidence_timing="own", min_confidence=2.0)
    pipe = Pipeline(p, rec.sample_rate, torch.float64)
    gated = pipe.estimate(rec.audio)
    plain = Pipeline(p.replace(voice="srmr"), rec.sample_rate, torch.float64).estimate(rec.audio)
    frames = frame_signal(rec.audio.double(), pipe.frame_length, pipe.hop)
    if timing == "xcorr":
        n = pipe.frame_length
        corr = np.array([[np.sum(f[0][max(0, -k):n - max(0, k)] * f[1][max(0, k):n - max(0, -k)])
                          for k in range(-pipe.max_lag, pipe.max_lag + 1)] for f in frames.numpy()])
    else:
        corr = gcc(frames, pipe.max_lag, timing).numpy()
    own = np.array([numpy_peak_ratio(c) for c in corr])
    phat = np.array([numpy_peak_ratio(c) for c in gcc(frames, pipe.max_lag, "phat").numpy()])
    expected = np.where(own > 2.0, plain.ratio.numpy(), 0.0)
    np.testing.assert_allclose(gated.ratio.numpy(), expected, rtol=1e-9, atol=0)
    # The two gates disagree on some frames, so the test tells them apart.
    assert int(((own > 2.0) != (phat > 2.0)).sum()) > 0
    assert 0 < int(gated.good.sum()) < int(plain.good.sum())
    alone = Pipeline(p.replace(voice="confidence"), rec.sample_rate, torch.float64).estimate(rec.audio)
    np.testing.assert_allclose(alone.ratio.numpy(), own, rtol=1e-9)


@pytest.mark.parametrize("timing", ["whitened_gcc", "learned_phat"])
def test_stream_rows_of_an_own_gate(example, timing):
    """A stateful and a learned timing's own confidence gates the stream as offline."""
    rec = example.recordings[2]
    p = Params(voice="srmr+confidence", timing=timing, frame_s=0.2, step=0.5, low=0.5, high=20.0,
               confidence_timing="own", min_confidence=1.05)
    pipe = Pipeline(p, rec.sample_rate)
    track = pipe.estimate(rec.audio.float())
    plain = Pipeline(p.replace(voice="srmr"), rec.sample_rate).estimate(rec.audio.float())
    ref = torch.where(plain.confidence > 1.05, plain.ratio, torch.zeros_like(plain.ratio))
    torch.testing.assert_close(track.ratio, ref, rtol=0, atol=0)
    assert 0 < int(track.good.sum()) < int(plain.good.sum())
    assert_stream_rows_equal_estimate(p, rec.audio.float(), rec.sample_rate)


def test_grid_and_tpe_with_an_own_gate(example, tmp_path):
    recs = example.split("train")
    base = Params(ear_distance_m=example.ear_distance_m, confidence_timing="own", min_confidence=1.5)
    space = SearchSpace(voice=("srmr+confidence", "srmr"), timing=("scot",),
                        frame_s=(0.2, 0.3, 0.1), step=(0.5, 1.0, 0.5),
                        low=(1.0, 2.0, 0.5), high=(4.0, 7.0, 3.0))
    assert assert_grid_equals_pipeline(recs, space, base) > 10
    # The selection depends on the timing: the grid, which shares it, refuses two.
    from torchdoa.tuning.grid import grid_search

    with pytest.raises(ValueError, match="own confidence.*one timing at a time"):
        grid_search(recs, SearchSpace(voice=("srmr+confidence",), timing=("phat", "scot"),
                                      frame_s=(0.2, 0.2, 0.1), step=(0.5, 0.5, 0.5)), base,
                    progress=False)
    # TPE scores each trial with its own timing, on lattice rows shared by the timings.
    tpe = tpe_search(recs, "joint", SearchSpace(voice=("srmr+confidence",), timing=("phat", "scot")),
                     base, n_trials=12, seed=0, storage=str(tmp_path / "o.journal"), progress=False)
    assert {t.params["timing"] for t in tpe.trials} == {"phat", "scot"}
    assert assert_trials_equal_pipeline(recs, tpe.trials, base, rel=1e-4) > 0


def test_gated_fit_is_the_best_gate_and_band_by_hand():
    """fit_gated_thresholds against a numpy search over the same candidates: masks
    counted by hand, the gate's levels numpy quantiles of the speech confidences."""
    from torchdoa.functional.metrics import objectives_from_counts
    from torchdoa.tuning.thresholds import GATE_QUANTILES, candidate_pairs, fit_gated_thresholds

    rng = np.random.default_rng(3)
    ratios, gates, speech, sq = [], [], [], []
    for n in (300, 200, 250):
        s = rng.random(n) < 0.6
        g = 1.0 + rng.gamma(2.0, 1.0, n)
        # Confident speech frames are accurate, the others not: a gate pays off.
        e = np.where(g > 2.5, rng.normal(0, 0.05, n), rng.normal(0, 0.6, n))
        ratios.append(torch.tensor(np.where(s, rng.uniform(1, 5, n), rng.uniform(0, 3, n))))
        gates.append(torch.tensor(g))
        speech.append(torch.tensor(s))
        sq.append(torch.tensor(e ** 2))
    w = torch.tensor([1.0, 2.0, 1.0], dtype=torch.float64)
    for min_recall in (0.0, 0.5):
        low, high, c = fit_gated_thresholds(ratios, gates, speech, sq, w, 0.3, "joint",
                                            min_recall=min_recall)
        pairs = candidate_pairs(ratios).numpy()
        r_np, g_np, s_np, e_np = ([x.numpy() for x in xs] for xs in (ratios, gates, speech, sq))
        pooled = np.concatenate([g[s] for g, s in zip(g_np, s_np, strict=True)])
        best = (np.inf, None)
        for level in [1.0] + list(np.quantile(pooled, GATE_QUANTILES)):
            for lo, hi in pairs:
                keep = [(r > lo) & (r < hi) & (g > level) for r, g in zip(r_np, g_np, strict=True)]
                hits = [k & s for k, s in zip(keep, s_np, strict=True)]
                cnt = [[float(k.sum()) for k in keep], [float(s.sum()) for s in s_np],
                       [float(h.sum()) for h in hits],
                       [float(e[h].sum()) for h, e in zip(hits, e_np, strict=True)]]
                cnt = [torch.tensor(x, dtype=torch.float64) for x in cnt]
                obj = objectives_from_counts(*cnt, w, 0.3)
                recall = float((obj["recall"] * w).sum() / w.sum())
                value = float(obj["joint"]) if recall >= min_recall else np.inf
                if value < best[0]:
                    best = (value, (lo, hi, level))
        assert (low, high, c) == pytest.approx(best[1], rel=1e-12)
        assert c > 1.0  # the gate was chosen


def test_compare_weightings_fits_the_own_gate_per_fold(example):
    """Each recording's held-out MAE is the pipeline's at its fold's fitted (low, high,
    min_confidence), the gate reading the timing's own peak ratio; with ``track`` its
    track metrics are ``evaluate --track``'s of that pipeline."""
    from torchdoa.core.tracking import recording_track, score_recording_track, weighted_track_metrics
    from torchdoa.experiments.compare import compare_weightings, gate_inputs
    from torchdoa.tuning.thresholds import fit_gated_without, track_frames

    recs = example.recordings
    base = Params(ear_distance_m=example.ear_distance_m, step=0.5, voice="srmr+confidence",
                  confidence_timing="own", track_min_weight=0.0)
    (row,) = compare_weightings(recs, base, ["scot"], [0.2], fit_min_confidence=True,
                                min_recall=0.5, track=True)
    per = []
    p = base.replace(timing="scot", frame_s=0.2)
    ratios, gates = gate_inputs(p, recs)
    weights = torch.tensor([r.weight for r in recs], dtype=torch.float64)
    frames = [track_frames(Pipeline(p, r.sample_rate).estimate(r.audio), r) for r in recs]
    speech, sq = [f["speech"] for f in frames], [f["error"].square() for f in frames]
    for i, rec in enumerate(recs):
        low, high, c = fit_gated_without(i, ratios, gates, speech, sq, weights, 0.2, "joint",
                                         min_recall=0.5)
        assert row.min_confidence_by_recording[rec.id] == c
        track = Pipeline(p.replace(low=low, high=min(high, 1e9), min_confidence=c),
                         rec.sample_rate).estimate(rec.audio)
        speech_i, truth = rec.labels.frames(track.times)
        kept = track.good & speech_i
        err = np.degrees((track.azimuth.double()[kept] - truth[kept]).abs().numpy())
        expected = float(err.mean()) if err.size else math.inf
        assert row.mae_by_recording[rec.id] == pytest.approx(expected, rel=1e-4)
        per.append(score_recording_track(recording_track(track, rec, p), track.times, rec,
                                          good=track.good, azimuth=track.azimuth))
        assert row.track_by_recording[rec.id] == pytest.approx(per[-1], rel=1e-4, nan_ok=True)
    assert row.track == pytest.approx(weighted_track_metrics(per, [r.weight for r in recs]),
                                      rel=1e-4, nan_ok=True)
    assert 0.0 < row.track["coverage"] <= 1.0  # a track was born and followed the talker
    assert any(c > 1.0 for c in row.min_confidence_by_recording.values())
    with pytest.raises(ValueError, match="confidence-gated selector"):
        compare_weightings(recs, base.replace(voice="srmr"), ["phat"], [0.2], fit_min_confidence=True)
    with pytest.raises(ValueError, match="reads min_confidence itself"):
        compare_weightings(recs, base, ["phat_or_whitened_gcc"], [0.2], fit_min_confidence=True)


def test_compare_write_config_fits_the_gate_on_every_recording(example, tmp_path, capsys):
    """compare --write-config: the thresholds and gate fitted on all recordings by the
    folds' rule; evaluate --config reads them back."""
    import json

    from torchdoa.cli import main
    from torchdoa.experiments.compare import gate_inputs
    from torchdoa.io.config import load_params
    from torchdoa.tuning.thresholds import fit_gated_thresholds, track_frames

    out = tmp_path / "own.toml"
    assert main(["compare", "--weightings", "scot", "--frames", "0.2", "--step", "0.5",
                 "--voice", "srmr+confidence", "--confidence-timing", "own",
                 "--fit-min-confidence", "--min-recall", "0.5", "--write-config", str(out),
                 "--no-progress"]) == 0
    capsys.readouterr()
    written = load_params(out)
    recs = example.recordings
    p = Params(ear_distance_m=example.ear_distance_m, step=0.5, voice="srmr+confidence",
               confidence_timing="own", timing="scot", frame_s=0.2)
    ratios, gates = gate_inputs(p, recs)
    frames = [track_frames(Pipeline(p, r.sample_rate).estimate(r.audio), r) for r in recs]
    weights = torch.tensor([r.weight for r in recs], dtype=torch.float64)
    low, high, c = fit_gated_thresholds(ratios, gates, [f["speech"] for f in frames],
                                        [f["error"].square() for f in frames], weights, 0.2,
                                        "joint", min_recall=0.5)
    assert (written.low, written.high, written.min_confidence) == pytest.approx((low, high, c))
    assert (written.timing, written.voice, written.confidence_timing) == ("scot", "srmr+confidence", "own")
    assert "Held out" in out.read_text()
    # the ear distance was the dataset's: left out of the file, read back from the dataset
    assert "ear_distance_m" not in out.read_text() and written.ear_distance_m == Params().ear_distance_m
    # The header's command gives the options that differ from the defaults, not the fits.
    command = out.read_text().splitlines()[0]
    assert "--step 0.5" in command and "--min-recall 0.5" in command and "--low" not in command
    assert main(["evaluate", "--config", str(out), "--split", "all", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    ref = Pipeline(written.replace(ear_distance_m=example.ear_distance_m), recs[0].sample_rate).evaluate(recs)
    assert got["objectives"]["joint"] == pytest.approx(ref.objectives["joint"], rel=1e-9)
    assert main(["compare", "--weightings", "scot,phat", "--frames", "0.2",
                 "--write-config", str(out)]) != 0
    assert "writes one configuration" in capsys.readouterr().err
