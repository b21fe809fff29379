"""The streaming module against `torchdoa estimate`'s rows, eager, scripted and exported."""
import csv
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from torchdoa.cli import main
from torchdoa.config import Params
from torchdoa.dataset import example_path, load_dataset
from torchdoa.streaming import StreamingDOA, script

CONFIGS = {"default": {}, "po": {"voice": "po"}, "scot": {"timing": "scot"},
           # the causal selectors: a history window longer than the frame
           "causal": {"voice": "srmr_causal", "history": "0.6"},
           "learned": {"voice": "learned", "low": "0.5", "high": "2"},
           "silero": {"voice": "silero", "low": "0.5", "high": "2"},
           # a row selector gated by the stream-level silero-vad
           "srmr+silero": {"voice": "srmr+silero"},
           # a stateful timing with a network: the causal noise estimate, the band weights
           "learned_phat": {"timing": "learned_phat"}}
FIELDS = {"history": "history_s"}
# A stateful timing's noise sums are float32, added in another order in the offline
# blocks than frame by frame: its ITD and azimuth agree to this relative tolerance.
ITD_RTOL = {"learned_phat": 1e-4}
# learned_phat's network runs in float32 on a block of frames offline and on one frame in
# the stream; where a frame's peak is flat the refined lag moves by up to a few 1e-4
# samples (measured: 4e-4 on one frame of this recording): a thousandth of a sample is the bound.
ITD_ATOL = {"learned_phat": 1e-3 / 16000}


def flags_of(name):
    return [arg for k, v in CONFIGS[name].items() for arg in (f"--{k}", v)]


def params_of(name):
    kw = {FIELDS.get(k, k): v for k, v in CONFIGS[name].items()}
    return Params(**{k: type(getattr(Params(), k))(v) for k, v in kw.items()})


@pytest.fixture(scope="module")
def recording():
    return load_dataset(example_path()).recordings[0]


@pytest.fixture(scope="module")
def wav_path(recording):
    return example_path() / f"{recording.id}.flac"


def estimate_rows(wav, flags, tmp_path) -> np.ndarray:
    """The rows of `torchdoa estimate`'s CSV, azimuth in rad."""
    out = tmp_path / "track.csv"
    assert main(["estimate", str(wav), "--out", str(out), *flags]) == 0
    with open(out) as fh:
        reader = csv.reader(fh)
        assert next(reader) == ["time_s", "itd_s", "azimuth_deg", "ratio", "good", "confidence"]
        rows = np.array([[float(v) for v in row] for row in reader])
    rows[:, 2] = np.deg2rad(rows[:, 2])
    return rows


def stream(module, audio: torch.Tensor, sizes) -> np.ndarray:
    module.reset()
    out, i = [], 0
    for n in sizes:
        if i >= audio.size(1):
            break
        out.append(module(audio[:, i:i + n].contiguous()))
        i += n
    return torch.cat(out).double().numpy()


def assert_rows_equal(rows: np.ndarray, ref: np.ndarray, itd_rtol: float = 0.0,
                     itd_atol: float = 1e-8) -> None:
    assert rows.shape == ref.shape
    np.testing.assert_allclose(rows[:, 0], ref[:, 0], atol=1e-5)          # time
    np.testing.assert_allclose(rows[:, 1], ref[:, 1], atol=itd_atol, rtol=itd_rtol)  # itd
    np.testing.assert_allclose(rows[:, 2], ref[:, 2], atol=1e-4, rtol=itd_rtol)  # azimuth
    np.testing.assert_allclose(rows[:, 3], ref[:, 3], rtol=1e-4)          # ratio
    np.testing.assert_array_equal(rows[:, 4], ref[:, 4])                 # good
    np.testing.assert_allclose(rows[:, 5], ref[:, 5], rtol=1e-4)          # confidence


def sizes_for(kind, total, rng):
    if kind == "random":
        return rng.integers(1, 3000, size=total).tolist()
    if kind == "whole":
        return [total]
    return [kind] * (total // kind + 1)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_stream_rows_equal_estimate(name, recording, wav_path, tmp_path):
    ref = estimate_rows(wav_path, flags_of(name), tmp_path)
    assert len(ref) > 50 and 0 < ref[:, 4].sum() < len(ref)
    audio = recording.audio
    module = StreamingDOA(params_of(name), recording.sample_rate)
    rng = np.random.default_rng(0)
    for kind in (160, 1000, "whole", "random"):
        rows = stream(module, audio, sizes_for(kind, audio.size(1), rng))
        assert_rows_equal(rows, ref, ITD_RTOL.get(name, 0.0), ITD_ATOL.get(name, 1e-8))
    # Sample-by-sample and 7-sample chunks on a prefix: its rows are the track's first rows.
    for size, seconds in ((1, 1.0), (7, 2.5)):
        prefix = audio[:, : int(seconds * recording.sample_rate)]
        rows = stream(module, prefix, sizes_for(size, prefix.size(1), rng))
        assert len(rows) >= 3
        assert_rows_equal(rows, ref[: len(rows)], ITD_RTOL.get(name, 0.0), ITD_ATOL.get(name, 1e-8))
    scripted = script(StreamingDOA(params_of(name), recording.sample_rate))
    assert_rows_equal(stream(scripted, audio, sizes_for("random", audio.size(1), rng)), ref,
                      ITD_RTOL.get(name, 0.0), ITD_ATOL.get(name, 1e-8))


def test_reset_and_bounded_state():
    module = StreamingDOA(Params(voice="po"))
    state = {k: v.shape for k, v in module.state_dict().items()}
    gen = torch.Generator().manual_seed(1)
    first = torch.cat([module(torch.randn(2, 16000, generator=gen)) for _ in range(3)])
    for _ in range(30):  # 8 minutes of audio
        module(torch.randn(2, 16000 * 16, generator=gen))
    assert {k: v.shape for k, v in module.state_dict().items()} == state
    assert module.counters[0] == 3 * 16000 + 30 * 16000 * 16
    module.reset()
    gen.manual_seed(1)
    again = torch.cat([module(torch.randn(2, 16000, generator=gen)) for _ in range(3)])
    torch.testing.assert_close(again, first, rtol=0, atol=0)
    assert float(again[0, 0]) == pytest.approx(0.17)  # first frame's centre after reset
    assert float(again[0, 3]) == 1.0                   # and its onset ratio r_0


def test_silero_is_not_exported_with_torch_export():
    from torchdoa.streaming import export_program

    with pytest.raises(ValueError, match="torchscript"):
        export_program(StreamingDOA(Params(voice="silero", low=0.5, high=2.0)))


def test_chunk_errors():
    module = StreamingDOA()
    with pytest.raises(ValueError, match=r"\(2, n\)"):
        module(torch.zeros(1, 100))
    with pytest.raises(ValueError, match="float32"):
        module(torch.zeros(2, 100, dtype=torch.float64))
    bad = torch.zeros(2, 100)
    bad[0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        module(bad)


# The consumer on the robot PC: plain torch and numpy, never torchdoa.
CONSUMER = textwrap.dedent("""
    import json, sys
    import numpy as np
    import torch
    fmt, path, audio_path, sizes_path, out_path = sys.argv[1:]
    audio = torch.from_numpy(np.load(audio_path))
    sizes = np.load(sizes_path).tolist()
    out, i = [], 0
    if fmt == "torchscript":
        extra = {"torchdoa.json": ""}
        module = torch.jit.load(path, _extra_files=extra)
        meta = json.loads(extra["torchdoa.json"])
        for n in sizes:
            out.append(module(audio[:, i:i + n].contiguous()))
            i += n
    else:
        extra = {"torchdoa.json": ""}
        program = torch.export.load(path, extra_files=extra)
        meta = json.loads(extra["torchdoa.json"])
        step = program.module()
        shapes = meta["state"]
        state = [torch.zeros(shapes["tail"]), torch.zeros(shapes["previous"]),
                 torch.zeros(shapes["counters"], dtype=torch.int64)]
        for n in sizes:
            rows, valid, *state = step(audio[:, i:i + n].contiguous(), *state)
            out.append(rows[valid])
            i += n
    assert meta["columns"] == ["time_s", "itd_s", "azimuth_rad", "ratio", "good", "confidence"]
    assert "torchdoa" not in sys.modules
    np.save(out_path, torch.cat(out).double().numpy())
""")


@pytest.mark.parametrize("fmt,name", [("torchscript", "default"), ("torchscript", "po"),
                                      ("torchscript", "scot"), ("torchscript", "causal"),
                                      ("torchscript", "learned"), ("torchscript", "silero"),
                                      ("torchscript", "srmr+silero"),
                                      ("torchscript", "learned_phat"), ("pt2", "default"),
                                      ("pt2", "learned"), ("pt2", "learned_phat")])
def test_exported_module_in_plain_torch(fmt, name, recording, wav_path, tmp_path):
    ref = estimate_rows(wav_path, flags_of(name), tmp_path)
    path = tmp_path / f"doa.{fmt}"
    assert main(["export", "-o", str(path), "--format", fmt, *flags_of(name)]) == 0
    audio = recording.audio.numpy()
    rng = np.random.default_rng(3)
    sizes = [1] * 40 + [7] * 20 + rng.integers(1, 2500, size=2000).tolist()
    sizes = np.array(sizes[: int(np.searchsorted(np.cumsum(sizes), audio.shape[1])) + 1])
    np.save(tmp_path / "audio.npy", audio)
    np.save(tmp_path / "sizes.npy", sizes)
    consumer = tmp_path / "consumer.py"
    consumer.write_text(CONSUMER)
    out = tmp_path / "rows.npy"
    # Run from tmp_path so that the repository's torchdoa is not on the path.
    proc = subprocess.run([sys.executable, str(consumer), fmt, str(path), str(tmp_path / "audio.npy"),
                           str(tmp_path / "sizes.npy"), str(out)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_rows_equal(np.load(out), ref, ITD_RTOL.get(name, 0.0), ITD_ATOL.get(name, 1e-8))


def call_rows(module, audio: torch.Tensor, sizes):
    """Each call's rows and then the flush's, as ``(rows, call index)`` with index -1 for
    the flush."""
    module.reset()
    out, calls, i = [], [], 0
    for j, n in enumerate(sizes):
        if i >= audio.size(1):
            break
        rows = module(audio[:, i:i + n].contiguous())
        out.append(rows)
        calls += [j] * rows.size(0)
        i += n
    rows = module.flush()
    out.append(rows)
    calls += [-1] * rows.size(0)
    return torch.cat(out), calls


@pytest.mark.parametrize("name", ["po", "causal", "srmr+silero", "learned_phat"])
def test_two_stages_give_the_same_rows_one_chunk_later(name, recording):
    """``stream_stages = 2``: the frames' selection runs in the chunk after the one that
    completes them, so each row comes one call later (the last ones from ``flush``), and
    the rows are the one-stage stream's to the bit, with chunks shorter and longer than
    the hop (several frames in one chunk, frames completed while others wait)."""
    audio = recording.audio.float()
    rng = np.random.default_rng(1)
    one = StreamingDOA(params_of(name), recording.sample_rate)
    two = StreamingDOA(params_of(name).replace(stream_stages=2), recording.sample_rate)
    for kind in (160, "random"):
        sizes = sizes_for(kind, audio.size(1), rng)
        ref, ref_calls = call_rows(one, audio, sizes)
        rows, calls = call_rows(two, audio, sizes)
        assert len(ref) > 20
        assert torch.equal(rows, ref)
        assert ref_calls[-1] >= 0  # the one-stage stream leaves nothing to flush
        assert calls == [c + 1 if c + 1 < len(sizes) and sum(sizes[:c + 1]) < audio.size(1) else -1
                         for c in ref_calls]
    scripted = script(StreamingDOA(params_of(name).replace(stream_stages=2), recording.sample_rate))
    sizes = sizes_for(160, audio.size(1), rng)
    assert torch.equal(call_rows(scripted, audio, sizes)[0], call_rows(one, audio, sizes)[0])


def test_two_stages_run_one_stage_per_chunk(recording, monkeypatch):
    """With frames more than a chunk apart, no 10 ms chunk runs both a frame's timing and
    a frame's selection: the work that made the frame's chunk the slowest is split."""
    from torchdoa.core.frame_model import FrameModel

    audio = recording.audio.float()
    calls = []
    for method in ("timings", "selector_rows"):
        original = getattr(FrameModel, method)

        def counted(self, *args, _original=original, _method=method):
            calls.append(_method)
            return _original(self, *args)

        monkeypatch.setattr(FrameModel, method, counted)
    for stages, most in ((1, 2), (2, 1)):
        module = StreamingDOA(Params(voice="po", stream_stages=stages), recording.sample_rate)
        per_chunk, rows = [], 0
        for i in range(0, audio.size(1), 160):
            calls.clear()
            rows += module(audio[:, i:i + 160].contiguous()).size(0)
            per_chunk.append(len(calls))
        assert rows > 20 and max(per_chunk) == most
        assert per_chunk.count(0) > 0.9 * len(per_chunk)


def test_stages_are_validated_and_not_exported_with_torch_export():
    from torchdoa.streaming import export_program

    for bad in (0, 4, 1.5):
        with pytest.raises(ValueError, match="stream_stages"):
            Params(stream_stages=bad)
    with pytest.raises(ValueError, match="stream_stages"):
        export_program(StreamingDOA(Params(stream_stages=2)))
