"""Labels to frames, and the paper's metrics (Eq. 12 to 16, ``../shared/METHOD.md``).

Everything is a torch op over leading batch dimensions, so the same functions score
one parameter set or millions of (low, high) pairs at once.
"""
import math
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

OBJECTIVES = ("classification", "doa", "joint", "joint_reg")


def frame_rows(times: Tensor, start_s: Tensor) -> Tensor:
    """Each frame's label row: the last row starting at or before its centre, -1 before
    the first. ``times (frames,)`` s, ``start_s (rows,)`` sorted; ``(frames,)`` int64."""
    return torch.searchsorted(start_s.to(torch.float64).contiguous(), times.to(torch.float64),
                              right=True) - 1


def _in_rows(t: Tensor, row: Tensor, row_start_s: Tensor, row_end_s: Tensor) -> Tensor:
    """Whether each frame time lies in ``[row_start_s, row_end_s)``, the bounds of its
    :func:`frame_rows` row gathered per frame (any value where ``row`` is -1)."""
    return (row >= 0) & (t >= row_start_s) & (t < row_end_s)


def label_frames(times: Tensor, start_s: Tensor, end_s: Tensor, azimuth_start_deg: Tensor,
                 azimuth_end_deg: Tensor) -> Tuple[Tensor, Tensor]:
    """Which frames are speech, and their true azimuth.

    A frame is speech when its centre lies in ``[start_s, end_s)`` of a row; its
    azimuth is the row's linear interpolation at that time.

    Args:
        times: ``(frames,)`` frame centres in seconds.
        start_s, end_s, azimuth_start_deg, azimuth_end_deg: ``(rows,)``, sorted rows.

    Returns:
        bool ``(frames,)`` and ``(frames,)`` azimuth in rad (0 outside speech), float64.
    """
    t = times.to(torch.float64)
    if start_s.numel() == 0:
        return torch.zeros_like(t, dtype=torch.bool), torch.zeros_like(t)
    row = frame_rows(t, start_s)
    safe = row.clamp(min=0)
    s, e = start_s[safe], end_s[safe]
    speech = _in_rows(t, row, s, e)
    frac = (t - s) / (e - s)
    a0, a1 = azimuth_start_deg[safe], azimuth_end_deg[safe]
    az = torch.deg2rad(a0 + frac * (a1 - a0))
    return speech, torch.where(speech, az, torch.zeros_like(az))


# True azimuths within this band (degrees from straight ahead, either side) are near the
# interaural axis, where front and back meet: no front-back confusion is counted there.
CONFUSION_BAND_DEG = (75.0, 105.0)


def wrap_angle(x: Tensor) -> Tensor:
    """Angles in rad wrapped to ``[-pi, pi)``."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def mirror_azimuth(azimuth: Tensor) -> Tensor:
    """The front-back mirror ``pi - a`` (``-pi - a`` for ``a < 0``), rad: the direction
    a two-microphone ITD cannot tell from ``a``."""
    return torch.where(azimuth >= 0, math.pi - azimuth, -math.pi - azimuth)


def frontal_azimuth(azimuth: Tensor) -> Tensor:
    """The frontal direction with the same ITD, rad: ``a`` in the frontal half-plane,
    its mirror behind it. A frontal-only estimate (ITD to azimuth) is scored against
    this; ``(...)`` to ``(...)``."""
    return torch.where(azimuth.abs() > math.pi / 2, mirror_azimuth(azimuth), azimuth)


def angular_error(estimate: Tensor, truth: Tensor) -> Tuple[Tensor, Tensor]:
    """Error of a frontal-only estimate and whether it is a front-back confusion.

    A talker behind the head (``|truth| > 90 deg``) is scored against the truth's
    mirror, the frontal direction with the same ITD; a frame is *confused* when its
    truth lies outside :data:`CONFUSION_BAND_DEG` and the estimate is nearer the
    mirror than the truth. On frontal labels the error is ``estimate - truth``.

    ``(...)`` rad -> ``(...)`` error in rad, wrapped, and bool.
    """
    mirror = mirror_azimuth(truth)
    err = wrap_angle(estimate - frontal_azimuth(truth))
    lo, hi = (math.radians(a) for a in CONFUSION_BAND_DEG)
    outside = (truth.abs() < lo) | (truth.abs() > hi)
    nearer_mirror = wrap_angle(estimate - mirror).abs() < wrap_angle(estimate - truth).abs()
    return err, outside & nearer_mirror


def frame_counts(good: Tensor, speech: Tensor, error: Tensor,
                 confused: Optional[Tensor] = None) -> Dict[str, Tensor]:
    """Counts and error sums over frames.

    Args:
        good: bool ``(..., frames)``.
        speech: bool ``(frames,)`` (broadcast).
        error: ``(..., frames)`` azimuth error in rad (estimate minus truth).

    Returns:
        ``n_good``, ``n_speech``, ``tp`` (good speech frames), ``sse`` (rad^2),
        ``sae`` (rad) and ``n_confused`` (front-back confusions, where ``confused``
        is given) over the good speech frames, each ``(...)``.
    """
    hit = good & speech
    zero = torch.zeros_like(error)
    return {
        "n_good": good.sum(-1),
        "n_speech": speech.expand_as(good).sum(-1),
        "tp": hit.sum(-1),
        "sse": torch.where(hit, error.square(), zero).sum(-1),
        "sae": torch.where(hit, error.abs(), zero).sum(-1),
        "n_confused": (hit & confused).sum(-1) if confused is not None else torch.zeros_like(
            good.sum(-1)),
    }


def scores(n_good: Tensor, n_speech: Tensor, tp: Tensor, sse: Tensor) -> Dict[str, Tensor]:
    """Precision, recall, F1, MSE and whether the recording fails.

    F1 is 0 when no frame is good; the MSE is ``+inf`` and the recording fails when no
    good frame is speech (or none is good).

    Returns:
        ``precision``, ``recall``, ``f1``, ``mse`` (float64) and ``failed`` (bool), ``(...)``.
    """
    n_good = n_good.to(torch.float64)
    n_speech = n_speech.to(torch.float64)
    tp = tp.to(torch.float64)
    sse = sse.to(torch.float64)
    one = torch.ones_like(tp)
    precision = torch.where(n_good > 0, tp / torch.maximum(n_good, one), torch.zeros_like(tp))
    recall = torch.where(n_speech > 0, tp / torch.maximum(n_speech, one), torch.zeros_like(tp))
    denom = n_good + n_speech
    f1 = torch.where(denom > 0, 2.0 * tp / torch.maximum(denom, one), torch.zeros_like(tp))
    failed = tp == 0
    mse = torch.where(failed, torch.full_like(sse, math.inf), sse / torch.maximum(tp, one))
    return {"precision": precision, "recall": recall, "f1": f1, "mse": mse, "failed": failed}


def weighted_objectives(f1: Tensor, mse: Tensor, failed: Tensor, weights: Tensor,
                        frame_s, lam: float = 0.5) -> Dict[str, Tensor]:
    """The four objectives of Eq. 13 to 16 over the recordings of a split.

    Args:
        f1, mse, failed: ``(..., recordings)``.
        weights: ``(recordings,)`` sigma, or ``(..., recordings)`` (one set per fold).
        frame_s: frame size in seconds, a float or ``(...)``.
        lam: the frame-size regularisation lambda.

    Returns:
        ``classification`` (``-sum(sigma f1) / sum(sigma)``), ``doa``, ``joint`` and
        ``joint_reg``, each ``(...)``; ``+inf`` where any recording fails.
    """
    w = weights.to(torch.float64)
    total = w.sum(-1)  # (..., recordings) weights: one set per fold
    f1 = f1.to(torch.float64)
    mse = mse.to(torch.float64)
    fail = failed.any(-1)
    safe_mse = torch.where(failed, torch.zeros_like(mse), mse)
    safe_f1 = torch.where(failed, torch.ones_like(f1), f1)
    ratio = torch.where(failed, torch.zeros_like(mse), safe_mse / safe_f1)
    inf = torch.full(fail.shape, math.inf, dtype=torch.float64, device=f1.device)
    classification = -(w * f1).sum(-1) / total
    doa = (w * safe_mse).sum(-1) / total
    joint = (w * ratio).sum(-1) / total
    frame = torch.as_tensor(frame_s, dtype=torch.float64, device=f1.device)
    out = {
        "classification": torch.where(fail, inf, classification),
        "doa": torch.where(fail, inf, doa),
        "joint": torch.where(fail, inf, joint),
        "joint_reg": torch.where(fail, inf, joint + lam * frame.abs()),
    }
    return out


def soft_scores(weight: Tensor, speech: Tensor, sq_error: Tensor,
                eps: float = 1e-9) -> Dict[str, Tensor]:
    """F1 and MSE of soft selection weights, differentiable in ``weight`` and the error.

    With ``g`` the weights in ``[0, 1]`` and ``s`` the speech frames: ``tp = sum(g s)``,
    ``F1 = 2 tp / (sum(g) + sum(s))``, ``MSE = sum(g s e^2) / tp``: the hard scores
    when ``g`` is 0 or 1.

    Args:
        weight, sq_error: ``(..., frames)``; speech: bool ``(frames,)``.

    Returns:
        ``f1`` and ``mse``, ``(...)``.
    """
    s = speech.to(weight.dtype)
    tp = (weight * s).sum(-1)
    f1 = 2.0 * tp / (weight.sum(-1) + s.sum(-1) + eps)
    sq = torch.where(speech, sq_error, torch.zeros_like(sq_error))
    mse = (weight * s * sq).sum(-1) / (tp + eps)
    return {"f1": f1, "mse": mse}


def objectives_from_counts(n_good: Tensor, n_speech: Tensor, tp: Tensor, sse: Tensor,
                           weights: Tensor, frame_s, lam: float = 0.5) -> Dict[str, Tensor]:
    """The one place the objectives are assembled from per-recording counts.

    Args:
        n_good, n_speech, tp, sse: ``(..., recordings)`` counts (:func:`frame_counts`,
            or :mod:`torchdoa.functional.counts` for many threshold pairs at once).
        weights: ``(recordings,)`` sigma (or broadcastable ``(..., recordings)``); frame_s, lam:
            as :func:`weighted_objectives`.

    Returns:
        the four objectives ``(...)`` of :data:`OBJECTIVES`, and the per-recording
        ``f1``, ``mse``, ``precision``, ``recall`` and ``failed`` ``(..., recordings)``.
    """
    s = scores(n_good, n_speech, tp, sse)
    out = weighted_objectives(s["f1"], s["mse"], s["failed"], weights, frame_s, lam)
    out.update(s)
    return out


#: The per-recording metrics of a talker track (``evaluate --track``).
TRACK_METRICS = ("rmse_deg", "coverage", "false_track_frac", "onset_to_track_s", "front_back_confusion",
                 "front_back_after_turn", "front_back_resolved", "uncovered_onset", "uncovered_inactive",
                 "uncovered_off_target",
                 "uncovered_before_measurement", "false_measured_frac", "front_back_unasked")


def speech_turns(times: Tensor, start_s: Tensor, end_s: Tensor, joined_s: float = 1e-3) -> Tensor:
    """The talker turn of each frame: ``(frames,)`` int64, -1 outside speech.

    A turn is a run of label rows that touch (each starts within ``joined_s`` of the
    previous one's end): a talker who walks is labelled in several rows within one turn.
    Frames within a turn share the talker's place, the room's echoes and the noise of
    the moment, so their errors are not independent: a turn, not a frame, is the unit an
    interval over recordings resamples (:func:`paired_turn_bootstrap`).

    Args:
        times: ``(frames,)`` frame centres in seconds.
        start_s, end_s: ``(rows,)`` sorted label rows.
    """
    t = times.to(torch.float64)
    if start_s.numel() == 0:
        return torch.full(t.shape, -1, dtype=torch.int64)
    start, end = start_s.to(torch.float64), end_s.to(torch.float64)
    new_turn = torch.ones_like(start, dtype=torch.int64)
    new_turn[1:] = (start[1:] - end[:-1] > joined_s).to(torch.int64)
    turn_of_row = new_turn.cumsum(0) - 1
    row = frame_rows(t, start)
    safe = row.clamp(min=0)
    return torch.where(_in_rows(t, row, start[safe], end[safe]), turn_of_row[safe], torch.full_like(safe, -1))


def kept_turn_errors(error: Tensor, kept: Tensor, times: Tensor, start_s: Tensor,
                     end_s: Tensor) -> Tuple[Tensor, Tensor]:
    """The absolute errors (deg) of the kept frames and their talker turns
    (:func:`speech_turns`), each ``(kept,)``: what :func:`paired_turn_bootstrap` takes.

    Args:
        error: ``(frames,)`` azimuth error in rad.
        kept: bool ``(frames,)``, speech frames only (the good speech frames an MAE is
            taken over).
        times: ``(frames,)`` frame centres in seconds.
        start_s, end_s: ``(rows,)`` sorted label rows.
    """
    turns = speech_turns(times, start_s, end_s)
    return torch.rad2deg(error[kept].abs()), turns[kept]


def resample_counts(k: int, draws: int, seed: int) -> Tensor:
    """How many times each of ``k`` units (talker turns, recordings) is drawn, with
    replacement, in each of ``draws`` bootstrap draws of ``k`` from a generator seeded
    ``seed``: ``(draws, k)`` float64, each row summing to ``k``."""
    g = torch.Generator().manual_seed(seed)
    picks = torch.randint(k, (draws, k), generator=g) if k else torch.zeros(draws, 0, dtype=torch.long)
    return torch.zeros(draws, k, dtype=torch.float64).scatter_add_(
        1, picks, torch.ones(draws, k, dtype=torch.float64))


def percentile_interval(drawn: Tensor, level: float) -> Tuple[float, float]:
    """The central ``level`` interval of the bootstrap draws ``drawn (draws,)``: their
    ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles."""
    tail = (1.0 - level) / 2.0
    low, high = torch.quantile(drawn, torch.tensor([tail, 1.0 - tail], dtype=torch.float64)).tolist()
    return low, high


def paired_turn_bootstrap(abs_error_a: Tensor, turn_a: Tensor, abs_error_b: Tensor, turn_b: Tensor,
                          draws: int = 2000, level: float = 0.95,
                          seed: int = 0) -> Tuple[float, float, float]:
    """The difference of two methods' mean absolute errors on one recording, with a
    paired percentile bootstrap interval that resamples talker turns.

    Each draw takes the recording's turns with replacement, the same draw for both
    methods (paired: the turns a draw leaves out are left out of both, so what they share,
    the talker's place and the noise of the moment, cancels), and each method's mean
    absolute error over its own frames in those turns. The frames each method keeps
    may differ (each has its own selection); a draw in which one of them keeps no frame is
    left out.

    Args:
        abs_error_a, abs_error_b: ``(n_a,)``, ``(n_b,)`` absolute errors of the frames
            each method kept (any unit: the result is in it).
        turn_a, turn_b: their turns (:func:`speech_turns`), int64 ``>= 0``.
        draws, level, seed: bootstrap draws, the interval's coverage, the generator's seed.

    Returns:
        ``(mean_a - mean_b, low, high)``; NaNs where either method kept no frame.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if any(t.numel() > 0 and int(t.min()) < 0 for t in (turn_a, turn_b)):
        raise ValueError("paired_turn_bootstrap takes speech frames only (turn >= 0)")
    if abs_error_a.numel() == 0 or abs_error_b.numel() == 0:
        return math.nan, math.nan, math.nan
    ea, eb = abs_error_a.to(torch.float64), abs_error_b.to(torch.float64)
    turns = int(max(int(turn_a.max()), int(turn_b.max()))) + 1
    sum_a = torch.bincount(turn_a, ea, minlength=turns)
    sum_b = torch.bincount(turn_b, eb, minlength=turns)
    n_a = torch.bincount(turn_a, minlength=turns).to(torch.float64)
    n_b = torch.bincount(turn_b, minlength=turns).to(torch.float64)
    diff = float(ea.mean() - eb.mean())
    # only turns where either method kept a frame can change a draw's means
    used = (n_a > 0) | (n_b > 0)
    sum_a, sum_b, n_a, n_b = sum_a[used], sum_b[used], n_a[used], n_b[used]
    times_drawn = resample_counts(int(used.sum()), draws, seed)
    kept_a, kept_b = times_drawn @ n_a, times_drawn @ n_b
    ok = (kept_a > 0) & (kept_b > 0)
    d = (times_drawn @ sum_a)[ok] / kept_a[ok] - (times_drawn @ sum_b)[ok] / kept_b[ok]
    if d.numel() == 0:
        return diff, math.nan, math.nan
    return (diff,) + percentile_interval(d, level)


def recording_bootstrap(values: Tensor, weights: Tensor, baseline: Optional[Tensor] = None,
                        draws: int = 2000, level: float = 0.95,
                        seed: int = 0) -> Tuple[float, float, float]:
    """A weighted mean of per-recording figures, with a percentile bootstrap interval
    that resamples the recordings: how far a figure such as the sigma-weighted
    front-back share of a set of scenes rests on which scenes were drawn, where a few
    scenes carry most of it.

    Each draw takes the recordings with replacement and each figure's weighted mean over
    the drawn recordings where it is finite (NaN is left out, as in the figures' own
    weighted means). With ``baseline``, the same per-recording figure of another method on
    the same recordings, the estimate and each draw are the difference of the two means,
    the same recordings drawn for both (paired). A draw with no finite figure is left out.

    Args:
        values: ``(recordings,)`` the figure per recording.
        weights: ``(recordings,)`` their weights (sigma), ``>= 0``.
        baseline: ``(recordings,)`` the other method's figure, or None.
        draws, level, seed: bootstrap draws, the interval's coverage, the generator's seed.

    Returns:
        ``(estimate, low, high)``; NaNs where no recording has a finite figure.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    v = values.to(torch.float64)
    w = weights.to(torch.float64)
    if v.shape != w.shape or v.dim() != 1 or (baseline is not None and baseline.shape != v.shape):
        raise ValueError("recording_bootstrap takes one figure and one weight per recording, "
                         "(recordings,) each")
    if bool((w < 0).any()):
        raise ValueError("recording_bootstrap: weights must be >= 0")

    def weighted(x: Tensor, counts: Tensor) -> Tensor:
        ok = torch.isfinite(x)
        wx = torch.where(ok, w, torch.zeros_like(w))
        return (counts @ (wx * torch.where(ok, x, torch.zeros_like(x)))) / (counts @ wx)

    one = torch.ones(1, v.numel(), dtype=torch.float64)
    counts = resample_counts(v.numel(), draws, seed)
    estimate, drawn = weighted(v, one), weighted(v, counts)
    if baseline is not None:
        b = baseline.to(torch.float64)
        estimate, drawn = estimate - weighted(b, one), drawn - weighted(b, counts)
    drawn = drawn[torch.isfinite(drawn)]
    if drawn.numel() == 0 or not bool(torch.isfinite(estimate).all()):
        return float(estimate), math.nan, math.nan
    return (float(estimate),) + percentile_interval(drawn, level)


def first_turn_s(knot_t: Tensor, knot_deg: Tensor, min_deg: float = 30.0) -> Tuple[float, float]:
    """When the head's first turn of at least ``min_deg`` starts and ends: the time of the
    yaw knot where the head last stood still, and of the first knot after it by which the
    yaw has moved ``min_deg`` or more (knots ``(knots,)``, s and deg, linear between
    them); NaN, NaN when the head never turns that far."""
    t, y = knot_t.double(), knot_deg.double()
    start = 0
    for k in range(1, t.numel()):
        if float(y[k]) == float(y[k - 1]):
            start = k
        elif abs(float(y[k] - y[start])) >= min_deg - 1e-9:
            return float(t[start]), float(t[k])
    return math.nan, math.nan


def turn_separation_deg(azimuth_deg: Tensor, turn_deg: Tensor) -> Tensor:
    """How far apart a head turn of ``turn_deg (...)`` (deg, + = to the left) puts the
    frontal readings of a talker at relative azimuth ``azimuth_deg (...)`` after it and of
    the talker's mirror hypothesis, the path that gave the same readings before the turn
    (the world mirror about the head's axis then): ``(...)`` deg. The mirror sits at
    ``180 - azimuth - 2 turn`` relative to the turned head, so the separation is
    ``|asin(sin(azimuth)) - asin(sin(azimuth + 2 turn))|``: about twice the turn for a
    talker the turn faces, and near 0 for one who ends it near the interaural axis, whose
    two hypotheses the turn hardly tells apart."""
    a = torch.deg2rad(azimuth_deg.double())
    m = a + 2.0 * torch.deg2rad(torch.as_tensor(turn_deg, dtype=torch.float64))
    return torch.rad2deg((torch.asin(torch.sin(a)) - torch.asin(torch.sin(m))).abs())


def talker_azimuth_at(t: float, start_s: Tensor, end_s: Tensor, azimuth_start_deg: Tensor,
                      azimuth_end_deg: Tensor, yaw_start_deg: Tensor, yaw_end_deg: Tensor,
                      yaw_deg: float) -> float:
    """The talker's azimuth relative to the head (deg) at time ``t`` s, from the label rows
    ``(rows,)`` (sorted by start) and the head's yaw (deg) at each row's start and end and
    at ``t``: inside a row, the row's azimuth there (:func:`label_frames`); between rows,
    where the talker last was (the last row's end, a place in the world); before the
    first row, where it starts. NaN without rows."""
    if start_s.numel() == 0:
        return math.nan
    speech, truth = label_frames(torch.tensor([t], dtype=torch.float64), start_s, end_s,
                                 azimuth_start_deg, azimuth_end_deg)
    if bool(speech[0]):
        return math.remainder(math.degrees(float(truth[0])), 360.0)
    ended = torch.nonzero(end_s.double() <= t)
    if ended.numel() > 0:
        k = int(ended[-1])
        world = float(azimuth_end_deg[k] + yaw_end_deg[k])
    else:
        world = float(azimuth_start_deg[0] + yaw_start_deg[0])
    return math.remainder(world - yaw_deg, 360.0)


def same_place_since(times: Tensor, start_s: Tensor, world_start_deg: Tensor, world_end_deg: Tensor,
                     since_s: float, jump_deg: float = 20.0) -> Tensor:
    """Frames from ``since_s`` until the talker first moves to a new place: ``(frames,)``
    bool at frame times ``(frames,)``.

    The label rows ``(rows,)``, sorted by their start times ``start_s``, give the
    talker's world azimuth (deg: the row's relative azimuth plus the head's yaw) at each
    row's start and end. A talker who walks during
    a row stays one continuous place; a row that starts more than ``jump_deg`` from
    where the row before it ended is a new place, which no earlier head turn has
    observed, so a two-microphone array cannot tell its front from its back until the
    head turns again. NaN ``since_s`` gives no frames."""
    t = times.double()
    if not math.isfinite(since_s):
        return torch.zeros_like(t, dtype=torch.bool)
    stop = math.inf
    first = int((start_s < since_s).sum())  # rows from here start after since_s
    for k in range(max(first, 1), start_s.numel()):
        if abs(math.remainder(float(world_start_deg[k] - world_end_deg[k - 1]), 360.0)) > jump_deg:
            stop = float(start_s[k])
            break
    return (t >= since_s) & (t < stop)


def still_axis_crossing_s(start_s: Tensor, end_s: Tensor, az_start_deg: Tensor, az_end_deg: Tensor,
                          yaw_start_deg: Tensor, yaw_end_deg: Tensor, since_s: float,
                          still_deg: float = 0.5) -> float:
    """When the talker first crosses the interaural axis (the azimuth relative to the head
    passes +-90 deg) while the head stands still, at or after ``since_s``: a float, s;
    ``inf`` when that never happens.

    The label rows ``(rows,)`` give the relative azimuth (deg) at each row's start and
    end, linear between them the short way round, and the head's yaw (deg) there; a row
    whose yaw moves by more than ``still_deg`` is a head turn, which tells front from back
    again, so its crossings do not count. Why it matters: with the head still, a path
    that crosses the axis and its mirror after the crossing (the two meet on the axis)
    give the same ITD at every frame, so no measurement can tell which one the talker
    took; a head turn before the crossing told the side only up to it."""
    first = math.inf
    for k in range(start_s.numel()):
        s, e = float(start_s[k]), float(end_s[k])
        if e < since_s or abs(float(yaw_end_deg[k] - yaw_start_deg[k])) > still_deg:
            continue
        a0 = float(az_start_deg[k])
        d = math.remainder(float(az_end_deg[k]) - a0, 360.0)
        if d == 0.0:
            continue
        for axis in (90.0, -90.0):
            # the first u in [0, 1] with a0 + d u on the axis (mod 360)
            off = (axis - a0) % 360.0 if d > 0 else -((a0 - axis) % 360.0)
            if abs(off) <= abs(d):
                t = s + (off / d) * (e - s)
                if t >= since_s:
                    first = min(first, t)
    return first


def _first_times(hit: Tensor, row: Tensor, rows: int, times: Tensor) -> Tensor:
    """``(rows,)`` float64: the time of each row's first ``hit`` frame, ``inf`` where the
    row has none (frames ``(frames,)``: hit flags, rows, times)."""
    mine = hit & (row >= 0)
    first = torch.full((rows,), math.inf, dtype=torch.float64)
    return first.scatter_reduce(0, row[mine], times.double()[mine], "amin")


def _before_first(first: Tensor, speech: Tensor, row: Tensor, times: Tensor) -> Tensor:
    """``(frames,)`` bool: the speech frames before their row's ``first`` time
    (:func:`_first_times`; the whole row where it is ``inf``), and speech before the
    first row."""
    return speech & ((row < 0) | (times.double() < first[row.clamp(min=0)]))


def track_metrics(times: Tensor, track_azimuth_deg: Tensor, active: Tensor, speech: Tensor,
                  truth: Tensor, row: Tensor, row_start_s: Tensor, row_end_az: Tensor,
                  hit_deg: float = 10.0, false_deg: float = 20.0, yaw: Optional[Tensor] = None,
                  row_end_yaw: Optional[Tensor] = None,
                  after_turn: Optional[Tensor] = None, measured: Optional[Tensor] = None,
                  measured_azimuth: Optional[Tensor] = None,
                  resolved: Optional[Tensor] = None, asked: Optional[Tensor] = None) -> Dict[str, float]:
    """Metrics of a track against full-circle labels, over frame times ``(frames,)``.

    ``track_azimuth_deg`` and ``active``: the tracker's output; ``speech`` and ``truth``
    (rad): the labels at the frames; ``row``: each frame's label row (the last row
    starting at or before it, -1 before the first); ``row_start_s`` and ``row_end_az``
    ``(rows,)``: each row's start and its azimuth at its end (rad). ``yaw (frames,)`` and
    ``row_end_yaw (rows,)``: the head's yaw (rad) at the frames and at each row's end, for
    a head that turns: where the talker last was is a place in the world, so it is seen
    from the head at ``row_end_az + row_end_yaw - yaw`` (0 when not given).

    - ``rmse_deg``: over speech frames with an active track (full-circle error, so a
      front-back confusion counts at its size);
    - ``coverage``: the share of speech frames with a track within ``hit_deg``;
    - ``false_track_frac``: the share of non-speech frames with an active track more
      than ``false_deg`` from where the talker last was (held at the talker is not
      false; before the first row every active track is);
    - ``onset_to_track_s``: mean over rows of the time from the row's start to its
      first frame with a track within ``hit_deg`` (rows never reached are left out;
      NaN when none is reached);
    - ``front_back_confusion``: the share of speech frames, truth outside
      :data:`CONFUSION_BAND_DEG`, whose active track is nearer the truth's mirror;
    - ``front_back_after_turn``: the same share among the speech frames of
      ``after_turn (frames,)`` bool (those a head turn has told front from back: after
      the first turn, while the talker stays where the turn saw them,
      :func:`first_turn_s` and :func:`same_place_since`); NaN when not given or
      when it holds no counted frame;
    - ``front_back_resolved``: the same share among the speech frames of ``resolved
      (frames,)`` bool: ``after_turn`` until the talker also crosses the interaural axis
      while the head stands still (:func:`still_axis_crossing_s`), after which the
      measurements cannot tell the talker's path from its mirror; NaN as above;
    - ``front_back_unasked``: the share of those counted frames (``resolved``) confused
      while the tracker asked for no turn (``asked (frames,)`` bool false, its
      ``turn_request_deg`` 0): the confusions it was sure of, which its turn request
      would not have mended; NaN where ``asked`` or ``resolved`` is not given, or as
      above;
    - where the speech time not covered goes, as shares of the speech frames that add up
      to ``1 - coverage``: ``uncovered_onset``, a row's frames before its first frame
      with a track within ``hit_deg`` (the whole row where none is); after that,
      ``uncovered_inactive``, no active track, and ``uncovered_off_target``, an active
      track more than ``hit_deg`` away;
    - ``uncovered_before_measurement``: the share of speech frames before each row's
      first selected frame (``measured (frames,)`` bool) whose own frontal azimuth
      (``measured_azimuth``, rad) is within ``hit_deg`` of the truth's frontal image:
      time a tracker fed these frames can cover only by holding the place of an earlier
      turn, so where the talker has moved between turns it is onset time no tracker
      can win back; NaN when not given;
    - ``false_measured_frac``: the share of non-speech frames that are selected
      (``measured``) with a frontal azimuth more than ``false_deg`` from the frontal image
      of where the talker last was (every selected one before the first row): the false
      directions the selection feeds a tracker, whatever the tracker does with them, to
      read beside ``false_track_frac``; NaN when not given.
    """
    est = torch.deg2rad(track_azimuth_deg.double())
    on = active.bool() & torch.isfinite(est)
    err = wrap_angle(est - truth).abs()
    sp = speech.bool()
    on_sp = on & sp
    rmse = math.degrees(float(err[on_sp].square().mean().sqrt())) if bool(on_sp.any()) else math.nan
    hit = on_sp & (err <= math.radians(hit_deg))
    n_sp = max(int(sp.sum()), 1)
    coverage = float(hit.sum()) / n_sp
    quiet = ~sp
    last = torch.where(row >= 0, row_end_az[row.clamp(min=0)], torch.full_like(truth, math.nan))
    if yaw is not None and row_end_yaw is not None:
        last = wrap_angle(last + row_end_yaw[row.clamp(min=0)] - yaw.double())
    away = torch.where(torch.isfinite(last), wrap_angle(est - last).abs() > math.radians(false_deg),
                       torch.ones_like(on))
    false_frac = float((quiet & on & away).sum()) / max(int(quiet.sum()), 1)
    rows = row_start_s.numel()
    first = _first_times(hit, row, rows, times)
    reached = torch.isfinite(first)
    onset = float((first - row_start_s.double())[reached].mean()) if bool(reached.any()) else math.nan
    before = _before_first(first, sp, row, times)
    before_measurement = false_measured = math.nan
    if measured is not None and measured_azimuth is not None:
        near = (frontal_azimuth(truth) - measured_azimuth.double()).abs() <= math.radians(hit_deg)
        first_measured = _first_times(sp & measured.bool() & near, row, rows, times)
        before_measurement = float(_before_first(first_measured, sp, row, times).sum()) / n_sp
        # frontal images: a measurement cannot tell the talker's place from its mirror
        wrong = torch.where(torch.isfinite(last),
                            (frontal_azimuth(last) - measured_azimuth.double()).abs()
                            > math.radians(false_deg), torch.ones_like(sp))
        false_measured = float((quiet & measured.bool() & wrong).sum()) / max(int(quiet.sum()), 1)
    missed = sp & ~hit & ~before
    lo, hi = (math.radians(a) for a in CONFUSION_BAND_DEG)
    outside = sp & ((truth.abs() < lo) | (truth.abs() > hi))  # speech outside the band
    confused = on & outside & (wrap_angle(est - mirror_azimuth(truth)).abs() < err)
    fb = float(confused.sum()) / max(int(outside.sum()), 1)

    def confused_share(among: Optional[Tensor]) -> float:
        """The confused share of the counted speech frames ``among`` selects (NaN: none)."""
        if among is None or not bool((outside & among).any()):
            return math.nan
        return float((confused & among).sum()) / int((outside & among).sum())

    fb_turn, fb_resolved = confused_share(after_turn), confused_share(resolved)
    unasked = math.nan
    if asked is not None and not math.isnan(fb_resolved):
        unasked = float((confused & resolved & ~asked.bool()).sum()) / int((outside & resolved).sum())
    return {"rmse_deg": rmse, "coverage": coverage, "false_track_frac": false_frac,
            "onset_to_track_s": onset, "front_back_confusion": fb, "front_back_after_turn": fb_turn,
            "front_back_resolved": fb_resolved,
            "uncovered_onset": float(before.sum()) / n_sp,
            "uncovered_inactive": float((missed & ~on).sum()) / n_sp,
            "uncovered_off_target": float((missed & on).sum()) / n_sp,
            "uncovered_before_measurement": before_measurement,
            "false_measured_frac": false_measured, "front_back_unasked": unasked}
