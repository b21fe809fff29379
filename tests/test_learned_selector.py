"""The learned selector: its MLP, file format, training and ratio."""
import pytest
import torch

from torchdoa.config import Params
from torchdoa.dataset import example_path, load_dataset
from torchdoa.learn import train_selector
from torchdoa.pipeline import Pipeline
from torchdoa.selector import (
    FEATURES,
    FrameSelector,
    load_selector,
    save_selector,
    selector_probability,
)

FS = 16000


@pytest.fixture(scope="module")
def example():
    return load_dataset(example_path())


def test_selector_probability_is_the_mlp():
    torch.manual_seed(0)
    sel = FrameSelector(len(FEATURES), 16)
    sel.mean.normal_()
    sel.std.uniform_(0.5, 2.0)
    x = torch.randn(50, len(FEATURES))
    ref = torch.sigmoid(sel.net((x - sel.mean) / sel.std)).squeeze(-1)
    torch.testing.assert_close(selector_probability(x, sel.weight_list()), ref)
    torch.testing.assert_close(sel(x), ref)


def test_selector_save_load(tmp_path):
    sel = FrameSelector(len(FEATURES), 8)
    path = tmp_path / "s.pt"
    save_selector(sel, path, {"note": "test"})
    x = torch.randn(5, len(FEATURES))
    torch.testing.assert_close(load_selector(path)(x), sel(x))
    torch.save({"state_dict": sel.state_dict(), "hidden": 8, "features": ["a"], "meta": {}},
               tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="features"):
        load_selector(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not found"):
        load_selector(tmp_path / "missing.pt")
    packaged = load_selector()
    assert 1000 <= sum(p.numel() for p in packaged.parameters()) <= 10000


def test_train_selector_learns_a_rule():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(3000, len(FEATURES), generator=gen) * 3 + 1
    y = ((x[:, 0] > 1) & (x[:, 10] < 2)).float()
    sel = train_selector(x, y, hidden=16, epochs=300)
    xt = torch.randn(1000, len(FEATURES), generator=gen) * 3 + 1
    yt = ((xt[:, 0] > 1) & (xt[:, 10] < 2)).float()
    with torch.no_grad():
        acc = ((sel(xt) > 0.5).float() == yt).float().mean()
    assert acc > 0.95
    with pytest.raises(ValueError, match="no frames"):
        train_selector(x[:0], y[:0])


def test_learned_selector_ratio_is_a_probability(example):
    rec = example.recordings[0]
    track = Pipeline(Params(voice="learned", low=0.5, high=2.0), FS).estimate(rec.audio)
    assert bool(((track.ratio >= 0) & (track.ratio <= 1)).all())
    assert 0 < int(track.good.sum()) < len(track)
