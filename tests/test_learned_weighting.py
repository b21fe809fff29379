"""The learned band weighting of GCC-PHAT (learned_phat): its correlation and features
against numpy, its training on synthetic scenes of a talker beside a louder fan and on
kemar-dev (held-out loss), the stream against estimate, gradients, files and the CLI."""
import json
import math

import numpy as np
import pytest
import torch
from conftest import assert_stream_rows_equal_estimate, fan_scene

from torchdoa.cli import main
from torchdoa.core.pipeline import Pipeline
from torchdoa.functional.head import azimuth_from_itd
from torchdoa.functional.itd import frame_spectra, lag_basis
from torchdoa.functional.tf_weighting import (
    band_features,
    band_index,
    band_partials,
    band_weighted_phat,
    floored_weights,
)
from torchdoa.io.config import Params, load_params
from torchdoa.io.dataset import Labels, Recording, example_path, load_dataset
from torchdoa.tuning.weighting_training import (
    fit_weighting,
    frame_correlations,
    frame_errors,
    frame_losses,
    noise_only,
    train_weighting,
    weighting_dataset,
    weighting_loss,
)
from torchdoa.weightings.learned_phat import (
    BandWeightNet,
    load_weighting,
    save_weighting,
    weighting_meta,
)

FS = 16000


def random_spectra(seed: int, frames: int = 3, length: int = 40):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(frames, 2, length, generator=g, dtype=torch.float64)
    return x, frame_spectra(x)


def test_band_weighted_phat_against_numpy():
    """c_j = sum_k w_b(k) (a_k / n) Re(G_k / |G_k| exp(-2 pi i k j / n)), n = 2L."""
    x, spectra = random_spectra(0)
    bins, bands, k = spectra.size(-1), 7, 6
    basis = lag_basis(80, k, torch.float64)
    w = torch.rand(3, bands, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    got = band_weighted_phat(spectra, w, band_index(bins, bands), basis)
    X = np.fft.rfft(x.numpy(), 80)
    G = X[:, 0] * np.conj(X[:, 1])
    a = np.full(bins, 2.0)
    a[[0, -1]] = 1.0
    band = np.arange(bins) * bands // bins
    lags = np.arange(-k, k + 1)
    phase = np.exp(-2j * np.pi * np.arange(bins)[:, None] * lags[None, :] / 80)
    ref = np.real(((w.numpy()[:, band] * a / 80) * G / np.abs(G))[:, :, None] * phase).sum(1)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-10, atol=1e-12)
    # The band partials give the same correlation, and with every weight 1 plain PHAT.
    partials = band_partials(spectra, band_index(bins, bands), bands, basis)
    torch.testing.assert_close((w.unsqueeze(-2) @ partials).squeeze(-2), got)
    from torchdoa.functional.itd import gcc_from_spectra

    torch.testing.assert_close(partials.sum(-2), gcc_from_spectra(spectra, basis, "phat"))


def test_band_features_against_numpy():
    x, spectra = random_spectra(2, frames=2, length=30)
    bins, bands = spectra.size(-1), 5
    g = torch.Generator().manual_seed(3)
    noise = torch.cat([torch.rand(2, 2 * bins, generator=g, dtype=torch.float64),
                       torch.randn(2, 2 * bins, generator=g, dtype=torch.float64) * 0.3], -1)
    got = band_features(spectra, noise, band_index(bins, bands), bands).numpy()
    X = np.fft.rfft(x.numpy(), 60)
    band = np.arange(bins) * bands // bins

    def sums(v):
        return np.stack([v[..., band == b].sum(-1) for b in range(bands)], -1)

    pl, pr = sums(np.abs(X[:, 0]) ** 2), sums(np.abs(X[:, 1]) ** 2)
    G = sums(X[:, 0] * np.conj(X[:, 1]))
    n = noise.numpy()
    nl, nr = sums(n[:, :bins]), sums(n[:, bins:2 * bins])
    H = sums(n[:, 2 * bins:3 * bins] + 1j * n[:, 3 * bins:])
    p, q = (pl + pr) / 2, (nl + nr) / 2
    ref = np.stack([np.clip(np.log(p / q), -10, 15),
                    np.log(p) - np.log(p).mean(-1, keepdims=True),
                    np.log(q) - np.log(q).mean(-1, keepdims=True),
                    np.abs(G) ** 2 / (pl * pr), np.abs(H) ** 2 / (nl * nr),
                    np.real(G * np.conj(H)) / (np.abs(G) * np.abs(H)),
                    np.log(pl / pr), np.log(nl / nr),
                    np.broadcast_to((np.arange(bands) + 0.5) / bands, p.shape)], -1)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)
    assert np.all(got[..., 3] <= 1 + 1e-12)  # a band's coherence, Cauchy-Schwarz


def test_gradients_reach_the_spectra_the_noise_and_the_weights():
    _, spectra = random_spectra(4, frames=2, length=12)
    bins = spectra.size(-1)
    index = band_index(bins, 4)
    basis = lag_basis(24, 3, torch.float64)
    g = torch.Generator().manual_seed(5)
    noise = torch.cat([torch.rand(2, 2 * bins, generator=g, dtype=torch.float64) + 0.1,
                       torch.randn(2, 2 * bins, generator=g, dtype=torch.float64) * 0.1], -1)
    w = torch.rand(2, 4, generator=g, dtype=torch.float64)
    s = spectra.clone().requires_grad_(True)
    n = noise.clone().requires_grad_(True)
    wr = w.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: band_features(a, b, index, 4), (s, n))
    assert torch.autograd.gradcheck(lambda a, b: band_weighted_phat(a, b, index, basis), (s, wr))


def scene_recording(rid: str, snr_db: float, talker: float, noise: float, seed: int,
                    quiet_s: float = 1.0, weight: float = 1.0) -> Recording:
    """A fan_scene with its label: the talker from ``quiet_s`` to the end (2 s later) at
    the azimuth of its delay."""
    audio = fan_scene(snr_db, talker, noise, seed, quiet_s=quiet_s, talk_s=2.0).float()
    az = math.degrees(float(azimuth_from_itd(torch.tensor(talker / FS, dtype=torch.float64), 0.18)))
    return Recording(rid, audio, FS, Labels.from_rows([[quiet_s, quiet_s + 2.0, az, az]]), weight=weight)


def test_trained_weighting_finds_the_talker_beside_a_louder_fan():
    """Trained on 16 scenes of other talker and fan delays (at 0 and -5 dB), the
    weighting finds the talker of a new scene (delays and signals it never saw) where
    plain PHAT returns the fan's delay: every frame within half a sample at 0 dB; at
    -5 dB most frames (measured: 12 of 14; one frame keeps the fan's delay, see
    benchmarks/README.md), where whitened_gcc holds every frame."""
    rng = np.random.default_rng(0)
    pairs = []
    while len(pairs) < 16:
        talker, fan = rng.uniform(-9.0, 9.0, 2)
        if abs(talker - fan) > 3.0:
            pairs.append((talker, fan))
    train = [scene_recording(f"s{i}", (0.0, -5.0)[i % 2], t, n, seed=10 + i)
             for i, (t, n) in enumerate(pairs)]
    params = Params(frame_s=0.2, step=0.5)
    net = train_weighting(weighting_dataset(train, params, [0.2], ()), steps=600)
    for snr in (0.0, -5.0):
        audio = fan_scene(snr, 3.4, -6.0, seed=99, quiet_s=1.0, talk_s=1.5).float()
        lags = {}
        for timing in ("phat", "learned_phat"):
            track = Pipeline(params.replace(timing=timing), FS, weighting=net).estimate(audio)
            inside = track.times.numpy() - 0.1 >= 1.0
            lags[timing] = track.itd.numpy()[inside] * FS
        assert lags["phat"].size >= 10
        assert np.all(np.abs(lags["phat"] + 6.0) < 0.5)
        found = np.abs(lags["learned_phat"] - 3.4) < 0.5
        assert found.all() if snr == 0.0 else found.mean() > 0.75, lags["learned_phat"]


def test_training_lowers_the_held_out_loss_on_kemar_dev(kemar):
    """Trained on the six recordings without robot noise (and their mixtures with each
    other's noise), the network lowers the soft DOA loss and the MAE of r05 and r08,
    the robot-noise recordings it never saw, below plain PHAT's and its own start's."""
    recs = kemar.recordings
    params = Params(ear_distance_m=kemar.ear_distance_m)
    train = [r for r in recs if r.id not in ("r05", "r08")]
    held = weighting_dataset([r for r in recs if r.id in ("r05", "r08")], params, [0.34], ())
    data = weighting_dataset(train, params, [0.34], (0.0, 10.0))
    val = data.recording % 3 == 2
    net = train_weighting(data.subset(~val), data.subset(val), steps=200)
    start = train_weighting(data, steps=0)
    with torch.no_grad():
        after = float(weighting_loss(net, held))
        assert after < float(weighting_loss(None, held))
        assert after < float(weighting_loss(start, held))
    learned, phat = frame_errors(net, held, params, FS), frame_errors(None, held, params, FS)
    for r in range(2):
        assert learned[held.recording == r].mean() < phat[held.recording == r].mean()


def test_noise_only_leaves_out_the_speech_and_its_margin():
    audio = torch.arange(16 * FS, dtype=torch.float32).expand(2, -1) / FS
    rec = Recording("x", audio, FS, Labels.from_rows([[2.0, 5.0, 0.0, 0.0], [9.0, 10.0, 0.0, 0.0]]))
    t = noise_only(rec, margin_s=0.5)[0].numpy()
    assert t.min() == 0.0 and t.max() == pytest.approx(16.0 - 1.0 / FS)
    inside = ((t >= 1.5) & (t <= 5.5)) | ((t >= 8.5) & (t <= 10.5))
    assert not inside.any()
    assert t.size == pytest.approx((16.0 - 4.0 - 2.0) * FS, abs=4)


def packaged_weights_on_a_fan_scene():
    """The packaged network's unfloored band weights on 0.1 s frames of a fan scene, with
    what the floor tests need beside them: ``(net, geometry, frames, spectra, basis,
    state, noise, w)``, ``state`` a new stream's and ``noise`` its estimate per frame."""
    from torchdoa.core.frame_model import geometry_of
    from torchdoa.functional.framing import frame_signal
    from torchdoa.weightings.learned_phat import LearnedPHAT

    net = load_weighting()  # the packaged network: most bands near 0, a few near 1
    geometry = geometry_of(Params(timing="learned_phat", frame_s=0.1, step=0.5), FS)
    frames = frame_signal(fan_scene(0.0, 3.0, -2.0), geometry.frame_length, geometry.hop)
    spectra = frame_spectra(frames)
    basis = lag_basis(2 * geometry.frame_length, geometry.max_lag, torch.float64)
    plain = LearnedPHAT(geometry, model=net).double()
    state = frames.new_zeros(plain.state_width())
    noise, _ = plain.estimate(frames, spectra, state)
    return net, geometry, frames, spectra, basis, state, noise, plain.band_weights(spectra, noise)


def test_band_floor_lifts_every_band_between_the_network_and_phat():
    """band_floor f: the correlation is band_weighted_phat with weights f + (1 - f) w of
    the network's w (by hand here), f = 1 is plain PHAT, and the pipeline passes the
    option through; a floor outside [0, 1] is refused."""
    from torchdoa.functional.itd import gcc_from_spectra
    from torchdoa.weightings.learned_phat import LearnedPHAT

    net, geometry, frames, spectra, basis, state, noise, w = packaged_weights_on_a_fan_scene()
    params = Params(timing="learned_phat", frame_s=0.1, step=0.5)
    assert float(w.min()) < 0.01 < 0.5 < float(w.max())
    for floor in (0.0, 0.3, 1.0):
        lifted = LearnedPHAT(geometry, model=net, band_floor=floor).double()
        got, _ = lifted.sequence(frames, spectra, basis, state)
        want = band_weighted_phat(spectra, floor + (1 - floor) * w, band_index(spectra.size(-1), net.bands),
                                  basis)
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(got, gcc_from_spectra(spectra, basis, "phat"), rtol=1e-9, atol=1e-12)
    # The pipeline builds its weighting with the option.
    pipe = Pipeline(params.replace(band_floor=0.3), FS, weighting=net)
    assert pipe.model.weightings[0].band_floor == 0.3
    with pytest.raises(ValueError, match="band_floor must be in"):
        Params(band_floor=1.5)
    with pytest.raises(ValueError, match="band_floor must be in"):
        LearnedPHAT(geometry, model=net, band_floor=-0.1)


def test_an_snr_floor_lifts_only_the_bands_above_the_noise():
    """band_floor_snr beta: each band's floor is f max(1 - beta N / P, 0), P and N the
    band's frame and noise powers (numpy here, from the spectra and the noise estimate);
    beta 0 is the floor alike. With a network that gives every band nothing, the floor
    alone decides: alike, it is plain PHAT and returns the louder fan's delay; scaled by
    the SNR (beta 3, snr_weighted_phat's default), the fan's bands get no floor and the
    talker's delay comes back."""
    from torchdoa.functional.noise import POWER_EPS
    from torchdoa.weightings.learned_phat import LearnedPHAT

    net, geometry, frames, spectra, basis, state, noise, w = packaged_weights_on_a_fan_scene()
    w = w.numpy()
    bins = spectra.size(-1)
    index = band_index(bins, net.bands).numpy()
    sp = spectra.numpy()
    power = 0.5 * (sp[..., 0, :, :] ** 2 + sp[..., 1, :, :] ** 2).sum(-2)  # (frames, bins)
    noise_power = 0.5 * (noise[..., :bins] + noise[..., bins:2 * bins]).numpy()
    band_p = np.stack([np.bincount(index, row, net.bands) for row in power])
    band_n = np.stack([np.bincount(index, row, net.bands) for row in noise_power])
    inverse_snr = np.exp(-np.clip(np.log(band_p + POWER_EPS) - np.log(band_n + POWER_EPS), -10, 15))
    assert 0.05 < float((inverse_snr > 1 / 3).mean()) < 0.95  # both kinds of band occur
    for beta in (0.0, 1.0, 3.0):
        f = 0.3 * np.maximum(1 - beta * inverse_snr, 0.0)
        lifted = LearnedPHAT(geometry, model=net, band_floor=0.3, band_floor_snr=beta).double()
        got, _ = lifted.sequence(frames, spectra, basis, state)
        want = band_weighted_phat(spectra, torch.from_numpy(f + (1 - f) * w),
                                  torch.from_numpy(index), basis)
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)

    silent = BandWeightNet(sample_rate=FS)
    with torch.no_grad():
        silent.net[-1].weight.zero_()
        silent.net[-1].bias.fill_(-30.0)  # every band's weight 1e-13
    audio = fan_scene(0.0, 3.4, -6.0, seed=99, quiet_s=1.0, talk_s=1.5)
    lags = {}
    for beta in (0.0, 3.0):
        p = Params(timing="learned_phat", frame_s=0.2, step=0.5, band_floor=0.5, band_floor_snr=beta)
        track = Pipeline(p, FS, torch.float64, weighting=silent).estimate(audio)
        inside = track.times.numpy() - 0.1 >= 1.0
        lags[beta] = track.itd.numpy()[inside] * FS
    assert lags[0.0].size >= 10
    assert np.all(np.abs(lags[0.0] + 6.0) < 0.5), lags[0.0]
    assert np.all(np.abs(lags[3.0] - 3.4) < 1.0) and np.median(np.abs(lags[3.0] - 3.4)) < 0.5, lags[3.0]
    with pytest.raises(ValueError, match="band_floor_snr must be"):
        Params(band_floor_snr=-1.0)
    with pytest.raises(ValueError, match="band_floor_snr must be"):
        LearnedPHAT(geometry, model=net, band_floor_snr=float("nan"))


def test_training_runs_the_network_under_its_band_floor():
    """train_weighting(band_floor=f): the training correlation is the partials weighted
    by f + (1 - f) w (by hand), PHAT's at f = 1, so at f = 1
    the loss does not depend on the network and Adam (no weight decay) leaves it where it
    started, while at f = 0.3 the same fit moves it."""
    train = [scene_recording(f"s{i}", 0.0, t, n, seed=30 + i)
             for i, (t, n) in enumerate([(3.0, -5.0), (-4.0, 6.0)])]
    params = Params(frame_s=0.2, step=0.5)
    data = weighting_dataset(train, params, [0.2], ())
    net = BandWeightNet(bands=data.features.size(1))
    w = net(data.features).detach()
    got = frame_correlations(net, data, 0.3).detach()
    want = ((0.3 + 0.7 * w).unsqueeze(-2) @ data.partials).squeeze(-2)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(floored_weights(w, 0.3), 0.3 + 0.7 * w)
    torch.testing.assert_close(frame_correlations(net, data, 1.0).detach(),
                               frame_correlations(None, data), rtol=1e-5, atol=1e-6)
    # Under band_floor_snr, the floor of each band scaled by max(1 - beta N / P, 0), N / P
    # from the features' log SNR (their first column).
    inverse_snr = torch.exp(-data.features[..., 0])
    f = 0.3 * torch.clamp(1 - 3.0 * inverse_snr, min=0.0)
    torch.testing.assert_close(frame_correlations(net, data, 0.3, 3.0).detach(),
                               ((f + (1 - f) * w).unsqueeze(-2) @ data.partials).squeeze(-2))

    def moved(floor):
        start = train_weighting(data, steps=0, seed=3)
        fit = train_weighting(data, steps=20, seed=3, weight_decay=0.0, band_floor=floor)
        return max(float((a - b).abs().max()) for a, b in
                   zip(start.state_dict().values(), fit.state_dict().values(), strict=True))

    assert moved(1.0) == 0.0
    assert moved(0.3) > 1e-4


@pytest.mark.parametrize("timing,floor,floor_snr", [("learned_phat", 0.0, 0.0),
                                                    ("learned_phat+integrated", 0.0, 0.0),
                                                    ("learned_phat", 0.01, 0.0),
                                                    ("agree_phat_learned_phat", 0.03, 3.0)])
def test_stream_rows_equal_estimate(kemar, timing, floor, floor_snr):
    rec = kemar.recordings[4]  # r05: robot motion noise
    params = Params(timing=timing, frame_s=0.2, step=0.5, ear_distance_m=kemar.ear_distance_m,
                    band_floor=floor, band_floor_snr=floor_snr)
    # The network reads logs and ratios of the float32 noise sums (a block's matrix
    # product against frame by frame): its weights move by ~1e-6, the peak by ~5e-5.
    assert_stream_rows_equal_estimate(params, rec.audio[:, :8 * FS].float(), FS, 1e-4)


def test_model_files(tmp_path):
    net = BandWeightNet(hidden=8)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_()
    save_weighting(net, tmp_path / "w.pt", {"note": "x"})
    back = load_weighting(tmp_path / "w.pt")
    feats = torch.randn(3, 256, 9)
    torch.testing.assert_close(back(feats), net(feats))
    assert 2000 < sum(p.numel() for p in load_weighting().net.parameters()) < 300000
    with pytest.raises(ValueError, match="not found"):
        Pipeline(Params(timing="learned_phat", weighting_model=str(tmp_path / "none.pt")))
    data = torch.load(tmp_path / "w.pt", weights_only=True)
    data["features"] = ["log_snr"]
    torch.save(data, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="features"):
        load_weighting(tmp_path / "old.pt")


def test_cli_trains_reports_held_out_and_writes_a_config(tmp_path, capsys):
    model, config = tmp_path / "w.pt", tmp_path / "learned.toml"
    assert main(["train-weighting", "-o", str(model), "--frames", "0.2", "--steps", "30",
                 "--holdout", "r05", "--write-config", str(config), "--json", "--band-floor", "0.05",
                 "--no-progress", "--plot", str(tmp_path / "bands.png")]) == 0
    assert (tmp_path / "bands.png").stat().st_size > 10_000
    out = json.loads(capsys.readouterr().out)
    assert out["meta"]["recordings"] == ["r01", "r03"]
    assert weighting_meta(model) == out["meta"] and out["meta"]["band_floor"] == 0.05
    assert {r["recording"]: r["split"] for r in out["recordings"]} == {
        "r01": "in sample", "r03": "in sample", "r05": "held out"}
    params = load_params(config)
    assert params.timing == "learned_phat" and params.weighting_model == str(model.resolve())
    assert params.band_floor == 0.05
    # The config's model is the file's: estimate's ITDs equal a pipeline built with it.
    ds = load_dataset(example_path())
    audio = ds.recordings[2].audio
    track = Pipeline(params, FS).estimate(audio)
    ref = Pipeline(params.replace(weighting_model=""), FS, weighting=load_weighting(model)).estimate(audio)
    torch.testing.assert_close(track.itd, ref.itd)
    assert main(["evaluate", "--config", str(config), "--json"]) == 0
    assert main(["train-weighting", "-o", str(model), "--holdout", "r09"]) == 2
    assert "r09" in capsys.readouterr().err


def four_fan_scenes():
    """Four labelled fan scenes of other talker and fan delays, with 1.5 s of the fan
    alone first (a second and more of noise, as the training's mixtures need)."""
    return [scene_recording(f"s{k}", snr, talker, noise, k, quiet_s=1.5, weight=1.0 + k % 2)
            for k, (snr, talker, noise) in enumerate([(0, 3, -6), (-5, -4, 5), (0, 2, 7), (-5, -5, -2)])]


def test_compare_chooses_the_floor_snr_inside_each_fold(tmp_path, capsys):
    """compare --choose band_floor_snr=...: fold i's inner score of each value is the
    held-out objective of a plain compare over the other recordings at that value (their
    own leave-one-out, networks trained without both), the fold takes the lowest, and the
    held-out recording is scored as a plain compare at the value its fold chose scores
    it; the value --write-config deploys is the best of the plain compares over all."""
    from torchdoa.experiments.compare import compare_weightings

    recs = four_fan_scenes()
    p = Params(band_floor=0.6, ear_distance_m=0.18)
    choices = (0.0, 3.0)
    (row,) = compare_weightings(recs, p, ["learned_phat"], frames=(0.2,), weighting_steps=5,
                                choices=("band_floor_snr", choices))
    inner = {b: [compare_weightings([r for r in recs if r.id != held.id], p.replace(band_floor_snr=b),
                                    ["learned_phat"], frames=(0.2,), weighting_steps=5)[0]
                 for held in recs] for b in choices}
    outer = {b: compare_weightings(recs, p.replace(band_floor_snr=b), ["learned_phat"], frames=(0.2,),
                                   weighting_steps=5)[0] for b in choices}
    for i, rec in enumerate(recs):
        scores = row.choice_scores_by_recording[rec.id]
        for b in choices:
            assert math.isfinite(scores[f"{b:g}"])
            assert scores[f"{b:g}"] == pytest.approx(inner[b][i].held_out_objective, rel=1e-12)
        best = min(choices, key=lambda b: inner[b][i].held_out_objective)
        assert row.chosen_by_recording[rec.id] == best
        assert row.mae_by_recording[rec.id] == pytest.approx(outer[best].mae_by_recording[rec.id], rel=1e-12)
    for b in choices:
        assert row.choice_scores[f"{b:g}"] == pytest.approx(outer[b].held_out_objective, rel=1e-12)
    deployed = min(choices, key=lambda b: outer[b].held_out_objective)
    assert row.chosen_option == "band_floor_snr" and row.choice_deployed == deployed
    # the values matter here: a fold's two scores differ, so the choice is not a tie
    assert any(abs(inner[0.0][i].held_out_objective - inner[3.0][i].held_out_objective) > 1e-6
               for i in range(len(recs)))

    from torchdoa.io.dataset import Dataset, write_dataset

    write_dataset(Dataset("scenes", FS, recs, ear_distance_m=0.18), tmp_path / "scenes")
    cfg = tmp_path / "chosen.toml"
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "scenes"), "--weightings", "learned_phat", "--frames", "0.2",
                 "--weighting-steps", "5", "--band-floor", "0.6", "--choose", "band_floor_snr=0,3",
                 "--write-config", str(cfg), "--json"]) == 0
    (written,) = json.loads(capsys.readouterr().out)["rows"]
    # the flac round trip moves the audio a little, so the CLI's run has its own scores
    best = min(written["choice_scores"], key=written["choice_scores"].get)
    assert load_params(cfg).band_floor_snr == written["choice_deployed"] == float(best)
    assert "--choose band_floor_snr=0,3" in cfg.read_text()
    with pytest.raises(ValueError, match="floor in training"):
        compare_weightings(recs, p, ["learned_phat"], frames=(0.2,), choices=("band_floor_snr", choices),
                           floor_in_training=True)
    with pytest.raises(ValueError, match="a timing with a model"):
        compare_weightings(recs, p, ["phat"], frames=(0.2,), choices=("band_floor_snr", choices))
    with pytest.raises(ValueError, match="at least 4 recordings"):
        compare_weightings(recs[:3], p, ["learned_phat"], frames=(0.2,), choices=("band_floor_snr", choices))
    with pytest.raises(ValueError, match="read at inference only"):
        compare_weightings(recs, p, ["learned_phat"], frames=(0.2,), choices=("noise_tc_s", choices))
    with pytest.raises(ValueError, match=r"disagree_confidence must be in \(0, 1\]"):
        compare_weightings(recs, p, ["agree_phat_learned_phat"], frames=(0.2,),
                           choices=("disagree_confidence", (0.5, 2.0)))
    with pytest.raises(ValueError, match="two or more distinct numbers"):
        compare_weightings(recs, p, ["learned_phat"], frames=(0.2,), choices=("band_floor_snr", (3, 3)))


def test_compare_trains_each_fold_without_its_recording(monkeypatch):
    """compare --weightings learned_phat: each fold's network is trained on the other
    recordings alone (the real training, watched), never on the one it scores."""
    import torchdoa.tuning.weighting_training as wt
    from torchdoa.experiments.compare import compare_weightings

    seen, floors = [], []
    real = wt.fit_weighting

    def watched(recordings, *args, **kwargs):
        seen.append([r.id for r in recordings])
        floors.append(kwargs["band_floor"])
        return real(recordings, *args, **kwargs)

    monkeypatch.setattr(wt, "fit_weighting", watched)
    recs = load_dataset(example_path()).recordings
    rows = compare_weightings(recs, Params(band_floor=0.2), ["learned_phat", "learned_phat+integrated"],
                              frames=(0.2,), weighting_steps=5)
    assert seen == [["r03", "r05"], ["r01", "r05"], ["r01", "r03"]] * 2
    # The floor comes at inference only unless floor_in_training puts it under the fit.
    assert floors == [0.0] * 6

    class Stop(Exception):
        pass

    def first_fold(recordings, *args, **kwargs):
        floors.append(kwargs["band_floor"])
        raise Stop

    monkeypatch.setattr(wt, "fit_weighting", first_fold)
    with pytest.raises(Stop):
        compare_weightings(recs, Params(band_floor=0.2), ["learned_phat"], frames=(0.2,),
                           weighting_steps=5, floor_in_training=True)
    assert floors[-1] == 0.2
    for row in rows:
        assert 0 < row.f1 <= 1 and math.isfinite(row.mse)
    # The integrated timing runs the network it is given: its first frame (a sum of one
    # frame) peaks where that network's learned_phat does, not where the packaged one's does.
    net = BandWeightNet(hidden=8)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(generator=torch.Generator().manual_seed(7))
    base = Params(timing="learned_phat", frame_s=0.2)
    audio = recs[0].audio[:, :FS]
    own = Pipeline(base, FS, weighting=net).estimate(audio).itd
    summed = Pipeline(base.replace(timing="learned_phat+integrated"), FS,
                      weighting=net).estimate(audio).itd
    packaged = Pipeline(base, FS).estimate(audio).itd
    assert float(summed[0]) == pytest.approx(float(own[0]), abs=1e-9)
    assert not torch.allclose(own, packaged)


def test_extra_recordings_are_trained_on_but_never_choose_the_checkpoint(monkeypatch):
    """fit_weighting(extra=...): the extra recordings' frames (and noise) enter the
    training set alone; early stopping scores every third of the given recordings."""
    import torchdoa.tuning.weighting_training as wt

    recs = load_dataset(example_path()).recordings  # r01, r03, r05
    extra = [scene_recording("x1", 0.0, 2.0, -5.0, seed=3)]
    seen = {}

    def watched(data, validation=None, **kwargs):
        seen["train"] = sorted(set(data.recording.tolist()))
        seen["validation"] = sorted(set(validation.recording.tolist()))
        return wt.new_network(data, 8, 0)

    monkeypatch.setattr(wt, "train_weighting", watched)
    wt.fit_weighting(recs, Params(frame_s=0.2), [0.2], snrs_db=(), extra=extra)
    # Indices: the given recordings 0..2, then the extra one, 3; the third (2) validates.
    assert seen == {"train": [0, 1, 3], "validation": [2]}
    with pytest.raises(ValueError, match="Hz"):
        odd = Recording("x2", extra[0].audio, 8000, extra[0].labels)
        wt.fit_weighting(recs, Params(frame_s=0.2), [0.2], extra=[odd])


def test_cli_extra_datasets_join_the_training(tmp_path, capsys):
    """train-weighting --extra DIR and compare --weighting-extra DIR read a dataset in the
    format (here the example itself, written elsewhere) and train on it as well: the
    network differs from the one trained without it, the meta says what was added."""
    from torchdoa.io.dataset import write_dataset

    ds = load_dataset(example_path())
    extra_dir = tmp_path / "extra"
    write_dataset(ds, extra_dir)
    plain, more = tmp_path / "a.pt", tmp_path / "b.pt"
    common = ["--frames", "0.2", "--steps", "20", "--json", "--no-progress"]
    assert main(["train-weighting", "-o", str(plain), *common]) == 0
    capsys.readouterr()
    assert main(["train-weighting", "-o", str(more), "--extra", str(extra_dir), *common]) == 0
    meta = json.loads(capsys.readouterr().out)["meta"]
    assert meta["extra_recordings"] == len(ds.recordings) and meta["extra"] == [str(extra_dir)]
    a, b = load_weighting(plain), load_weighting(more)
    assert not torch.allclose(a.mean, b.mean) or not all(
        torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))
    assert main(["compare", "--weightings", "learned_phat", "--frames", "0.2",
                 "--weighting-steps", "5", "--weighting-extra", str(tmp_path / "none"),
                 "--no-progress"]) == 2
    assert "none" in capsys.readouterr().err


def test_a_model_refuses_audio_of_another_rate(tmp_path, capsys):
    from torchdoa.selectors.learned import FrameSelector, load_selector, save_selector

    # The packaged models were trained on kemar-dev and simulated scenes, all at 16 kHz.
    assert load_weighting().sample_rate == 16000 and load_selector().sample_rate == 16000
    save_weighting(BandWeightNet(hidden=8, sample_rate=16000), tmp_path / "w.pt")
    save_selector(FrameSelector(hidden=8, sample_rate=16000), tmp_path / "s.pt")
    assert load_weighting(tmp_path / "w.pt").sample_rate == 16000
    assert load_selector(tmp_path / "s.pt").sample_rate == 16000
    weighting = Params(timing="learned_phat", weighting_model=str(tmp_path / "w.pt"))
    selector = Params(voice="learned", selector_model=str(tmp_path / "s.pt"))
    for params in (weighting, selector):
        Pipeline(params, 16000)
        with pytest.raises(ValueError, match=r"trained on 16000 Hz audio and this audio is "
                                             r"48000 Hz.*--resample 16000"):
            Pipeline(params, 48000)
    # A file written before the rate was recorded: unknown, and not checked.
    for name in ("w.pt", "s.pt"):
        data = torch.load(tmp_path / name, weights_only=True)
        del data["sample_rate"]
        torch.save(data, tmp_path / f"old_{name}")
    assert load_weighting(tmp_path / "old_w.pt").sample_rate == 0
    Pipeline(weighting.replace(weighting_model=str(tmp_path / "old_w.pt")), 48000)
    Pipeline(selector.replace(selector_model=str(tmp_path / "old_s.pt")), 48000)
    # Training records the rate of its recordings.
    ds = load_dataset(example_path())
    net = fit_weighting(ds.recordings[:2], Params(), [0.2], snrs_db=(), steps=2, hidden=4,
                        early_stopping=False)
    assert net.sample_rate == 16000
    save_weighting(net, tmp_path / "trained.pt")
    assert load_weighting(tmp_path / "trained.pt").sample_rate == 16000
    # The CLI: the example dataset at 48 kHz is refused under the packaged network with
    # the flag to pass, and runs with it.
    import soundfile as sf
    import torchaudio.functional as AF

    root = tmp_path / "ex48"
    root.mkdir()
    manifest = json.loads((example_path() / "dataset.json").read_text())
    manifest["sample_rate"] = 48000
    (root / "dataset.json").write_text(json.dumps(manifest))
    for rec in ds.recordings:
        (root / f"{rec.id}.csv").write_text((example_path() / f"{rec.id}.csv").read_text())
        sf.write(root / f"{rec.id}.flac", AF.resample(rec.audio.float(), 16000, 48000).T.numpy(), 48000)
    capsys.readouterr()
    assert main(["evaluate", str(root), "--timing", "learned_phat"]) == 2
    assert "--resample 16000" in capsys.readouterr().err
    assert main(["evaluate", str(root), "--timing", "learned_phat", "--resample", "16000"]) == 0


def test_phat_regret_adds_each_frames_excess_over_phat():
    """The regret term against numpy: each frame's cross-entropy under the network and
    under plain PHAT from the band partials, the softmax over lags at the training
    temperature against the label's Gaussian over the lags' azimuths; and trained with
    it, a network exceeds PHAT's loss on fewer of its frames' share than without."""
    ds = load_dataset(example_path())
    params = Params(frame_s=0.2, ear_distance_m=ds.ear_distance_m)
    data = weighting_dataset(ds.recordings, params, [0.2], snrs_db=(0.0,))
    net = train_weighting(data, steps=40, seed=2)  # weights moved off PHAT's
    mu, temperature, spread = 2.0, 0.05, math.radians(5.0)

    def ce(corr):
        z = corr / (temperature * np.abs(corr).max(-1, keepdims=True))
        log_p = z - z.max(-1, keepdims=True)
        log_p = log_p - np.log(np.exp(log_p).sum(-1, keepdims=True))
        err = (data.lag_azimuth.numpy()[None] - data.truth.numpy()[:, None]) / spread
        q = np.exp(-0.5 * err ** 2)
        q = q / q.sum(-1, keepdims=True)
        return -(q * log_p).sum(-1)

    partials = data.partials.double().numpy()
    with torch.no_grad():
        w = net(data.features).double().numpy()
    ours = ce(np.einsum("nb,nbl->nl", w, partials))
    phat = ce(partials.sum(1))
    sigma = data.weight.double().numpy()
    expected = (sigma * (ours + mu * np.maximum(ours - phat, 0.0))).sum() / sigma.sum()
    with torch.no_grad():
        got = float(weighting_loss(net, data, phat_regret=mu))
        plain = float(weighting_loss(net, data))
    assert got == pytest.approx(expected, rel=1e-4)
    assert plain == pytest.approx((sigma * ours).sum() / sigma.sum(), rel=1e-4)
    assert float(weighting_loss(None, data, phat_regret=mu)) == pytest.approx(
        (sigma * phat).sum() / sigma.sum(), rel=1e-4)  # PHAT has no regret against itself

    def excess(n):
        with torch.no_grad():
            mine = frame_losses(n, data)
            return float((torch.relu(mine - frame_losses(None, data)) * data.weight).sum()
                         / data.weight.sum())

    without = train_weighting(data, steps=150, seed=0)
    regret = train_weighting(data, steps=150, seed=0, phat_regret=4.0)
    assert excess(regret) < excess(without)


def test_choices_are_refused_with_a_clear_error():
    """compare --choose's checks, before any network is trained: an option read in
    training, repeated values, a whole-number option given a fraction (refused, not
    truncated to the integer below), a value the option's own check rejects."""
    from torchdoa.experiments.compare import check_choices, option_value

    ok = dict(weightings=["agree_phat_learned_phat"], floor_in_training=False, n_recordings=8)
    check_choices("agree_lags", [0, 1, 2], **ok)
    assert option_value("agree_lags", 2.0) == 2 and isinstance(option_value("agree_lags", 2.0), int)
    assert option_value("band_floor", 1) == 1.0 and isinstance(option_value("band_floor", 1), float)
    with pytest.raises(ValueError, match="whole numbers, got 1.5"):
        check_choices("agree_lags", [1, 1.5], **ok)
    with pytest.raises(ValueError, match="options read at inference only"):
        check_choices("frame_s", [0.2, 0.34], **ok)
    with pytest.raises(ValueError, match="two or more distinct"):
        check_choices("band_floor", [0.1, 0.1], **ok)
    with pytest.raises(ValueError, match="disagree_confidence"):
        check_choices("disagree_confidence", [0.5, 2.0], **ok)
