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


def fan_scene(snr_db: float, talker: float, noise: float, seed: int = 0, quiet_s: float = 1.0,
              talk_s: float = 1.5, fs: int = 16000) -> torch.Tensor:
    """``(2, time)`` float64: a fan (pink-ish noise and two blade tones) at ``noise``
    samples of delay throughout, and from ``quiet_s`` on a voiced talker (20 harmonics
    of a wavering 150 Hz, in syllables) at ``talker`` samples, ``snr_db`` below or above
    the fan."""
    rng = np.random.default_rng(seed)
    n = int((quiet_s + talk_s) * fs)
    t = np.arange(n) / fs
    white = rng.standard_normal(n + fs)
    fan = np.zeros_like(white)
    for i in range(1, len(white)):
        fan[i] = 0.95 * fan[i - 1] + white[i]
    fan = fan[fs:] / np.std(fan[fs:])
    fan += 0.5 * np.sin(2 * np.pi * 230 * t) + 0.3 * np.sin(2 * np.pi * 460 * t + 1.0)
    phase = 2 * np.pi * np.cumsum(150 * (1 + 0.03 * np.sin(2 * np.pi * 3 * t))) / fs
    talk = sum(np.sin(k * phase + rng.uniform(0, 2 * np.pi)) / k for k in range(1, 21))
    talk *= 0.3 + np.abs(np.sin(2 * np.pi * 2 * t))
    talk[t < quiet_s] = 0.0
    talk *= np.sqrt(np.mean(fan ** 2) / np.mean(talk[t >= quiet_s] ** 2) * 10 ** (snr_db / 10))
    left = talk + fan
    right = fractional_delay(talk, talker) + fractional_delay(fan, noise)
    return torch.from_numpy(np.stack([left, right]))


def stereo_with_delay(src: np.ndarray, delay: float, snr_db: float, rng) -> torch.Tensor:
    """Left = src, right = src delayed by ``delay`` samples, white noise at ``snr_db``."""
    left = src
    right = fractional_delay(src, delay)
    p = np.mean(src ** 2)
    noise = rng.standard_normal((2, len(src))) * np.sqrt(p / 10 ** (snr_db / 10))
    return torch.from_numpy(np.stack([left, right]) + noise)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def assert_grid_equals_pipeline(recordings, space, base, objective="joint", rel=1e-9,
                                dtype=torch.float64) -> int:
    """Run the grid over ``space`` and check every combination's ``objective`` against
    ``Pipeline.evaluate`` of that combination; returns how many were finite."""
    import math

    from torchdoa.pipeline import Pipeline
    from torchdoa.search import grid_search, threshold_pairs

    res = grid_search(recordings, space, base, dtype=dtype, progress=False, keep_all=objective)
    assert res.n_evaluated == space.n_combinations() == res.all_values.numel()
    pairs = threshold_pairs(space).tolist()
    n_finite = 0
    for vi, v in enumerate(res.voices):
        for ti, t in enumerate(res.timings):
            for fi, f in enumerate(res.frames):
                for si, s in enumerate(res.steps):
                    for pi, (lo, hi) in enumerate(pairs):
                        p = base.replace(voice=v, timing=t, frame_s=f, step=s, low=lo, high=hi)
                        ref = Pipeline(p, recordings[0].sample_rate, dtype).evaluate(recordings)
                        ref = ref.objectives[objective]
                        got = float(res.all_values[vi, ti, fi, si, pi])
                        if math.isinf(ref):
                            assert math.isinf(got), (p, got)
                        else:
                            n_finite += 1
                            assert got == pytest.approx(ref, rel=rel), p
    return n_finite


def assert_trials_equal_pipeline(recordings, trials, base, objective="joint", rel=1e-6) -> int:
    """Check each on-grid TPE trial's value against ``Pipeline.evaluate`` of its
    parameters; returns how many were finite."""
    import math

    from torchdoa.pipeline import Pipeline

    n_finite = 0
    for t in trials:
        low, high = t.user_attrs["low"], t.user_attrs["high"]
        if not 0 < low < high:
            assert math.isinf(t.value)
            continue
        options = {k: v for k, v in t.params.items()
                   if k not in ("voice", "timing", "frame_s", "step", "low_q", "high_q")}
        p = base.replace(voice=t.params["voice"], timing=t.params["timing"],
                         frame_s=round(t.params["frame_s"], 10), step=round(t.params["step"], 10),
                         low=low, high=high, **options)
        ref = Pipeline(p, recordings[0].sample_rate).evaluate(recordings).objectives[objective]
        if math.isinf(ref):
            assert math.isinf(t.value), p
        else:
            n_finite += 1
            assert t.value == pytest.approx(ref, rel=rel), p
    return n_finite


CONFIDENCE_COLUMN = 5  # the rows' peak ratio, after time, ITD, azimuth, ratio, good


def assert_rows_close(rows, ref, rtol: float, params) -> None:
    """Stream rows against ``estimate``'s: every column within ``rtol`` and 1e-6 (the
    ITD in s), the azimuth within the same 1e-6 s of ITD carried through the head model
    (``c / D`` rad per s, the Woodworth slope's least), so that a float32 difference of
    the refined peak is not counted twice as strictly in the azimuth as in the ITD.

    The confidence, the peak ratio ``r = p1 / p2``, is within ``rtol * (1 + r)`` of its
    value: each peak's float32 error is relative to the correlation's largest value
    (``p1``, the FFT's error scales with the whole spectrum), so the second peak's is
    ``r`` times its own size and the ratio's relative error ``(1 + r)`` times one
    peak's."""
    az = [2]
    conf = [CONFIDENCE_COLUMN] if ref.size(1) > CONFIDENCE_COLUMN else []
    other = [c for c in range(ref.size(1)) if c not in az + conf]
    torch.testing.assert_close(rows[:, other], ref[:, other], rtol=rtol, atol=1e-6)
    torch.testing.assert_close(rows[:, az], ref[:, az], rtol=rtol,
                               atol=1e-6 * params.c / params.ear_distance_m)
    for c in conf:
        assert torch.equal(torch.isfinite(rows[:, c]), torch.isfinite(ref[:, c]))
        r = ref[:, c].abs()
        bad = (rows[:, c] - ref[:, c]).abs() > rtol * (1 + r) * r + 1e-6
        assert not bool(bad.any()), (f"confidence column: {int(bad.sum())} of {len(r)} rows "
                                     f"differ, rows {bad.nonzero().flatten()[:5].tolist()}")


def assert_stream_rows_equal_estimate(params, audio, sample_rate: int, rtol: float = 1e-5
                                      ) -> None:
    """TorchScript (160-sample chunks) and pt2 (1000-sample chunks) rows equal
    ``estimate``'s, every column (``rtol`` of float32 arithmetic, summed in another
    order in blocks of frames than frame by frame)."""
    from torchdoa import Pipeline, StreamingDOA
    from torchdoa.core.streaming import export_program, initial_state, script

    track = Pipeline(params, sample_rate).estimate(audio)
    ref = torch.stack([track.times.float(), track.itd, track.azimuth, track.ratio,
                       track.good.float(), track.confidence], 1)
    module = script(StreamingDOA(params, sample_rate))
    rows = torch.cat([module(c) for c in torch.split(audio, 160, -1)])
    assert_rows_close(rows, ref, rtol, params)
    stream = StreamingDOA(params, sample_rate)
    step = export_program(stream).module()
    state = initial_state(stream.frame_length, stream.buffer_length, stream.previous_width)
    got = []
    for c in torch.split(audio, 1000, -1):
        out, valid, *state = step(c, *state)
        got.append(out[valid])
    assert_rows_close(torch.cat(got), ref, rtol, params)
