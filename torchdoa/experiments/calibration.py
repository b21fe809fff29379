"""Calibrating the ear distance ``D`` on labelled speech, as the paper's Sec. 1.2 does."""
import math
from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np
import torch

from ..core.pipeline import Pipeline
from ..functional.framing import frame_times
from ..functional.head import fit_ear_distance
from ..functional.metrics import frame_rows, frontal_azimuth
from ..io.config import Params
from ..io.dataset import Recording


@dataclass
class Calibration:
    ear_distance_m: float
    std_m: float
    n_frames: int
    n_rows: int
    ci95_m: Tuple[float, float] = (math.nan, math.nan)


def calibrate_ear_distance(recordings: Sequence[Recording], params: Params = Params(),
                           max_distance_m: float = 0.4, n_boot: int = 200,
                           seed: int = 0) -> Calibration:
    """Fit the ear distance to the ITDs of labelled speech frames (the paper's Sec. 1.2).

    ITDs are measured with ``params.timing`` over the lag range of
    ``max_distance_m`` (so a head wider than the nominal one is not clipped), on the
    speech frames of every recording; :func:`torchdoa.head.fit_ear_distance` gives a
    robust fit and a bootstrap over label rows (turns, whose frames share one
    reflection pattern) gives its standard deviation and 95 % interval.
    """
    if not recordings:
        raise ValueError("no recordings to calibrate on (is the split empty?)")
    wide = params.replace(ear_distance_m=max_distance_m)
    taus, azs, groups = [], [], []
    offset = 0
    for rec in recordings:
        pipe = Pipeline(wide, rec.sample_rate)
        tau, _ = pipe.features(rec.audio)
        times = frame_times(tau.numel(), pipe.frame_length, pipe.hop, rec.sample_rate)
        lab = rec.labels
        speech, truth = lab.frames(times)
        row = frame_rows(times, lab.start_s)
        taus.append(tau[speech].double())
        # ITDs of a talker behind the head are those of its frontal mirror
        azs.append(frontal_azimuth(truth[speech]))
        groups.append(row[speech] + offset)
        offset += len(lab)
    tau = torch.cat(taus)
    az = torch.cat(azs)
    group = torch.cat(groups)
    d = fit_ear_distance(tau, az, params.c, params.head)
    uniq = torch.unique(group)
    rng = np.random.default_rng(seed)
    boots = []
    members = [torch.nonzero(group == g).flatten() for g in uniq.tolist()]
    for _ in range(n_boot):
        pick = rng.integers(0, len(members), len(members))
        idx = torch.cat([members[i] for i in pick])
        try:
            boots.append(fit_ear_distance(tau[idx], az[idx], params.c, params.head))
        except ValueError:
            continue
    arr = np.array(boots) if boots else np.array([math.nan])
    return Calibration(d, float(arr.std(ddof=1)) if len(arr) > 1 else math.nan, int(tau.numel()),
                       len(members), (float(np.percentile(arr, 2.5)),
                                      float(np.percentile(arr, 97.5))))
