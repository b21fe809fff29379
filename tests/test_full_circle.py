"""A two-microphone ITD cannot tell a talker at ``a`` from one at its mirror ``180 - a``:
every scorer of a frontal-only estimate (evaluate, the grid and TPE lattice, gradient
tuning, the ear-distance calibration, selector training) must give the same numbers on
labels moved to the mirror behind the head as on the originals. Simulated datasets put
half their talkers behind the head."""
import dataclasses

import pytest
import torch

from torchdoa.io.config import Params, SearchSpace
from torchdoa.io.dataset import Labels, example_path, load_dataset


def mirrored(rec):
    """The recording with every label row at its front-back mirror (``a -> 180 - a``,
    ``-180 - a`` for negative ``a``), kept inside ``[-180, 180)``."""
    def m(a):
        out = torch.where(a >= 0, 180.0 - a, -180.0 - a)
        return torch.where(out >= 180.0, out - 360.0, out)

    lab = rec.labels
    return dataclasses.replace(rec, labels=Labels(lab.start_s, lab.end_s, m(lab.azimuth_start_deg),
                                                  m(lab.azimuth_end_deg)))


@pytest.fixture(scope="module")
def both():
    recs = load_dataset(example_path()).recordings
    back = [mirrored(r) for r in recs]
    assert all(bool((r.labels.azimuth_start_deg.abs() >= 90).all()) for r in back)
    return recs, back


def test_evaluate_grid_and_calibration_are_blind_to_front_back(both):
    from torchdoa.core.pipeline import Pipeline
    from torchdoa.experiments.calibration import calibrate_ear_distance
    from torchdoa.tuning.grid import grid_search

    front, back = both
    params = Params(ear_distance_m=0.18)
    a, b = (Pipeline(params).evaluate(rs) for rs in (front, back))
    assert b.objectives == pytest.approx(a.objectives)
    space = SearchSpace(voice=("srmr",), timing=("phat",), frame_s=(0.3, 0.3, 0.1),
                        step=(0.5, 1.0, 0.5), low=(1.0, 2.0, 0.5), high=(3.0, 6.0, 1.5))
    ga, gb = (grid_search(rs, space, params, progress=False, keep_all="joint") for rs in (front, back))
    assert torch.equal(torch.isinf(ga.all_values), torch.isinf(gb.all_values))
    fin = torch.isfinite(ga.all_values)
    assert torch.allclose(ga.all_values[fin], gb.all_values[fin], rtol=1e-9)
    ca, cb = (calibrate_ear_distance(rs, params, n_boot=5) for rs in (front, back))
    assert cb.ear_distance_m == pytest.approx(ca.ear_distance_m, rel=1e-9)


def test_gradient_and_selector_targets_are_blind_to_front_back(both):
    from torchdoa.tuning.gradient import tuning_frames
    from torchdoa.tuning.selector_training import recording_selector_frames

    front, back = both
    params = Params(ear_distance_m=0.18, frame_s=0.3)
    for fa, fb in zip(tuning_frames(front[:1], params), tuning_frames(back[:1], params), strict=True):
        assert torch.equal(fa.speech, fb.speech) and torch.allclose(fa.truth, fb.truth)
    ea, eb = (recording_selector_frames(rs[0], params) for rs in (front, back))
    assert torch.allclose(ea["error"], eb["error"])
