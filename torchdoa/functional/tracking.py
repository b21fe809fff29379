"""One talker's track over the full circle: a Bayes filter on a grid of world azimuths.

A two-microphone ITD gives a frontal azimuth ``a`` relative to the head, and so two
world directions: ``a + yaw`` and its mirror ``180 - a + yaw``. The filter keeps a
probability for each of ``bins`` world azimuths (1 degree at the default 360), so both
hypotheses live in it side by side; while the head turns they predict different world
directions for the next measurement, and the product of the likelihoods leaves the true
one. The belief is kept per talker speed too (``speeds`` angular speeds up to
``max_speed_deg_s``, a constant-velocity model on the grid: a walking talker keeps
moving between measurements); between measurements each speed's share moves by its speed
and diffuses (a random walk of ``walk_deg_s`` degrees per square-root second), and the
speeds mix with time constant ``speed_tc_s``. With ``still_walk_deg_s`` the speed-0 row is
a talker standing still, whose random walk is that instead (two modes, still and moving,
mixed as the speeds are: the interacting-multiple-model idea on the grid). A measurement
multiplies it by the mixture
``floor + w (vM(a + yaw) + vM(180 - a + yaw)) / 2`` of von Mises densities of
concentration ``1 / meas_std^2``, weighted by the measurement's weight ``w`` (its
confidence). A measurement that the track's belief does not expect (its predicted
likelihood below ``gate`` times the uniform's) is a candidate for a new talker
instead, when its weight is at least ``min_weight``.

With ``side_walk_deg_s`` a side filter (:func:`side_step`) runs beside it: a talker belief
that is never reset between tracks and a belief of sources fixed to the head, which share
each frame by what each expects; the track is put on the side the talker belief favours.

Track management, per stream: a track is born when ``birth_count`` candidates within
``birth_window_s`` agree within ``birth_gate_deg`` (either hypothesis), and takes a new
id; it is held through pauses (no accepted measurement) up to ``hold_s`` seconds and dies
after that. A track whose candidates for a new talker agree replaces it with a new id.
With ``pause_birth_s`` > 0, a candidate that comes after at least that long without a
measurement (none accepted, none a candidate) is born alone: a talker who starts a turn
somewhere new is followed from the turn's first frame instead of its ``birth_count``-th.
A track followed for less than ``confirm_s`` is young: it is held only ``young_hold_s``,
with ``young_yield`` it gives way to a candidate elsewhere, and with ``revive_s`` it comes
back (its id and age kept) on a frame it expects soon after it was dropped. With
``support_s``, a frame the selection rejected that the track still expects holds the
track as a measurement would, without moving its belief, up to ``support_s`` after its
last measurement.

State (all tensors, batched over ``(...)``): ``belief (..., speeds, bins)``, ``active``,
``track_id``, ``last_s`` (time of the last accepted measurement), ``now_s`` (time of
the last step), the recent candidates' head-frame azimuths, yaws (rad) and times,
each ``(..., birth_count)``, the ego-noise map, the track's birth time and ``heard_s``
(the last rejected frame that held it). The options are tensors broadcast against the batch, so
one run steps many parameter sets (the search of :mod:`torchdoa.tuning.track`). Pure
functions; the module in
:mod:`torchdoa.core.tracking` carries the state for a stream and for TorchScript.
"""
import math
from typing import List, Optional, Tuple

import torch
from torch import Tensor

from .metrics import frontal_azimuth, mirror_azimuth, wrap_angle

#: Names of the per-frame outputs, in the order :func:`track_step` returns them.
TRACK_COLUMNS = ["track_azimuth_deg", "track_std_deg", "track_id", "p_front", "active",
                 "turn_request_deg"]


def bin_centres(bins: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """World azimuths of the grid, rad in ``[-pi, pi)``: ``(bins,)``."""
    return -math.pi + (torch.arange(bins, dtype=dtype) + 0.5) * (2 * math.pi / bins)


def von_mises(grid: Tensor, mean: Tensor, kappa: Tensor) -> Tensor:
    """Von Mises density over the grid ``(bins,)`` about ``mean (...)`` with
    concentration ``kappa`` (broadcast to ``(...)``), normalised to sum 1 over the bins:
    ``(..., bins)``."""
    logp = kappa.unsqueeze(-1) * torch.cos(grid - mean.unsqueeze(-1))
    logp = logp - logp.amax(-1, keepdim=True)
    p = logp.exp()
    return p / p.sum(-1, keepdim=True)


def both_hypotheses(grid: Tensor, head_az: Tensor, yaw: Tensor, kappa: Tensor) -> Tensor:
    """The measurement's two world directions, ``(vM(a + yaw) + vM(pi - a + yaw)) / 2``,
    each summing to 1 over the bins: ``(..., bins)``."""
    return 0.5 * (von_mises(grid, wrap_angle(head_az + yaw), kappa)
                  + von_mises(grid, wrap_angle(mirror_azimuth(head_az) + yaw), kappa))


def spread(belief: Tensor, sigma: Tensor, shift: Tensor) -> Tensor:
    """Circular convolution of ``belief (..., speeds, bins)`` with a wrapped Gaussian of
    standard deviation ``sigma (..., speeds)`` rad (each row's random walk over ``dt``) centred at
    ``shift (..., speeds)`` rad (each speed's motion over ``dt``), by FFT: the shift is a
    phase ramp, so it is exact for any fraction of a bin. Linear, not clamped or
    normalised: ``(..., speeds, bins)``."""
    bins = belief.shape[-1]
    k = torch.fft.rfftfreq(bins, 1.0 / bins, dtype=belief.dtype)
    # characteristic function of the wrapped normal at integer frequencies
    gain = torch.exp(-0.5 * (k * sigma.unsqueeze(-1)) ** 2)
    phase = torch.polar(gain, -k * shift.unsqueeze(-1))
    return torch.fft.irfft(torch.fft.rfft(belief, dim=-1) * phase, bins, dim=-1)


def predict(belief: Tensor, sigma: Tensor, shift: Tensor) -> Tensor:
    """:func:`spread`, clamped at 0 and normalised to sum 1 over ``(speeds, bins)``:
    the belief one interval on, ``(..., speeds, bins)``."""
    out = spread(belief, sigma, shift).clamp(min=0.0)
    return out / out.sum((-2, -1), keepdim=True).clamp(min=1e-300)


def mirror_bins(belief: Tensor, yaw: Tensor) -> Tensor:
    """The belief ``(..., rows, bins)`` over world azimuth mirrored about the interaural
    axis of a head at yaw ``yaw (...)`` rad (broadcast against the belief's ``(...)``):
    world azimuth ``theta`` goes to ``2 yaw + pi - theta``, the direction with the same
    ITD (:func:`~torchdoa.functional.metrics.mirror_azimuth` in the head frame). On the
    grid of :func:`bin_centres` bin ``k`` takes bin ``s - k``, ``s = 2 yaw / step + bins /
    2 - 1``, read by linear interpolation where ``s`` falls between bins (exact at yaw
    0): ``(..., rows, bins)``."""
    bins = belief.shape[-1]
    s = 2.0 * yaw.to(belief.dtype) * (bins / (2 * math.pi)) + 0.5 * bins - 1.0
    base = torch.floor(s)
    frac = (s - base).unsqueeze(-1).unsqueeze(-1)
    lo = torch.remainder(base.to(torch.long).unsqueeze(-1) - torch.arange(bins), bins)
    lo = lo.unsqueeze(-2).expand(belief.shape)
    hi = torch.remainder(lo + 1, bins)
    return (1.0 - frac) * belief.gather(-1, lo) + frac * belief.gather(-1, hi)


def predict_within_sides(belief: Tensor, sigma: Tensor, shift: Tensor, yaw: Tensor, grid: Tensor,
                         reflect: Tensor, flip_rows: Tensor) -> Tensor:
    """:func:`predict` with the share ``reflect (...)`` of the belief that would cross the
    interaural axis of the head at yaw ``yaw (...)`` rad kept on its side instead: what
    each side's part of ``belief (..., speeds, bins)`` spreads across the axis is
    mirrored back (:func:`mirror_bins`), its speed reversed (the rows reversed, where
    ``flip_rows (...)``: the speeds of :func:`speed_grid` are symmetric), so a belief
    that is the same on both sides, as it is while the head never turns, moves exactly
    as :func:`predict` moves it, and one a head turn made lopsided stays so:
    ``(..., speeds, bins)``."""
    in_front = front_bins(grid, yaw).to(belief.dtype).unsqueeze(-2)
    out = spread(belief, sigma, shift)
    from_front = spread(belief * in_front, sigma, shift)
    from_back = out - from_front
    crossed = from_front * (1.0 - in_front) + from_back * in_front
    mirrored = mirror_bins(crossed, yaw)
    mirrored = torch.where(flip_rows.unsqueeze(-1).unsqueeze(-1), mirrored.flip(-2), mirrored)
    r = reflect.unsqueeze(-1).unsqueeze(-1)
    kept_front = ((1.0 - r) * (out * in_front).sum((-2, -1), keepdim=True)
                  + r * (belief * in_front).sum((-2, -1), keepdim=True))
    out = (out + r * (mirrored - crossed)).clamp(min=0.0)
    # Where the axis falls inside a bin (a yaw that is not a whole number of half bins)
    # the interpolated mirror puts part of the bin next to the axis on the wrong side, a
    # leak of about a percent of the belief per step from one side to the other: each
    # side is scaled to the mass the exact reflection keeps there.
    total = out.sum((-2, -1), keepdim=True).clamp(min=1e-300)
    front = (out * in_front).sum((-2, -1), keepdim=True)
    want_front = kept_front * total / belief.sum((-2, -1), keepdim=True).clamp(min=1e-300)
    scale = torch.where(in_front > 0, want_front / front.clamp(min=1e-300),
                        (total - want_front) / (total - front).clamp(min=1e-300))
    out = out * scale
    return out / out.sum((-2, -1), keepdim=True).clamp(min=1e-300)


def mix_rows(belief: Tensor, dt: Tensor, speed_tc_s: Tensor) -> Tensor:
    """The rows of ``belief (..., rows, bins)`` (its speeds, or still and moving) mixed
    towards their mean over ``dt (...)`` s with time constant ``speed_tc_s``: a talker
    keeps its motion for about that long. ``(..., rows, bins)``."""
    keep = torch.exp(-dt / speed_tc_s).unsqueeze(-1).unsqueeze(-1)
    return keep * belief + (1.0 - keep) * belief.mean(-2, keepdim=True)


def speed_grid(speeds: int, max_speed_deg_s: Tensor) -> Tensor:
    """The talker's angular speeds the filter keeps, rad/s, evenly from ``-max`` to
    ``+max`` (``max_speed_deg_s (...)``): ``(..., speeds)``; one speed is 0 (a random
    walk alone)."""
    unit = torch.linspace(-1.0, 1.0, speeds, dtype=max_speed_deg_s.dtype) if speeds > 1 else \
        torch.zeros(1, dtype=max_speed_deg_s.dtype)
    return torch.deg2rad(max_speed_deg_s).unsqueeze(-1) * unit


def front_bins(grid: Tensor, yaw: Tensor) -> Tensor:
    """Which world-azimuth bins ``grid (bins,)`` lie in front of the head at yaw
    ``yaw (...)`` rad: ``(..., bins)`` bool."""
    return wrap_angle(grid - yaw.unsqueeze(-1)).abs() < math.pi / 2


def track_summary(belief: Tensor, grid: Tensor, yaw: Tensor,
                  window: float = math.pi / 9) -> Tuple[Tensor, Tensor, Tensor]:
    """Head-frame azimuth (rad, full circle), its standard deviation (rad) and the front
    probability of a belief over azimuth ``(..., bins)`` at head yaw ``yaw (...)`` rad: the
    circular mean and spread of the belief within ``window`` of its largest bin, on the
    side of the head that holds more of the belief (the front when the two are equal, as
    a frontal-only estimate would say) and only on that side, so that a talker near 90
    degrees, whose two hypotheses touch, is not averaged with its mirror; and the
    belief's mass in front of the head."""
    in_front = front_bins(grid, yaw)
    p_front = (belief * in_front).sum(-1)
    side = torch.where((p_front >= 0.5 - 1e-9).unsqueeze(-1), in_front, ~in_front)
    peak = grid[(belief * side).argmax(-1)]
    near = wrap_angle(grid - peak.unsqueeze(-1)).abs() <= window
    w = belief * near * side
    mass = w.sum(-1).clamp(min=1e-300)
    c = (w * torch.cos(grid)).sum(-1) / mass
    s = (w * torch.sin(grid)).sum(-1) / mass
    mean = torch.atan2(s, c)
    r = torch.sqrt(c * c + s * s).clamp(min=1e-12, max=1.0)
    std = torch.sqrt(-2.0 * torch.log(r))
    return wrap_angle(mean - yaw), std, p_front


def side_step(talker: Tensor, heads: Tensor, meas: Tensor, head_meas: Tensor, weight: Tensor, valid: Tensor,
              yaw: Tensor, grid: Tensor, walk: Tensor, still_walk: Tensor, dt: Tensor, speed_tc_s: Tensor,
              floor: float = 0.02) -> Tuple[Tensor, Tensor]:
    """One frame of the side filter: ``talker (..., 2, bins)``, a belief over world azimuth
    in a walking row and a still one, kept on its side of the interaural axis as it moves
    (:func:`predict_within_sides`), and ``heads (..., bins)``, a belief over head-frame
    azimuth of sources fixed to the head (the robot's fan, its servos). Each moves over
    ``dt``: random walks of ``walk`` and ``still_walk`` rad (``(...)``) for the talker's
    rows, the rows mixing with time constant ``speed_tc_s``, and ``still_walk`` for the
    heads. A selected frame (``valid``) of weight ``weight (...)``, with both hypotheses
    ``meas (..., bins)`` in the world and ``head_meas`` in the head frame, each summing to
    1, goes to each belief by the share ``r`` of what each expects (``r = E_t / (E_t +
    E_h)``, equal priors): the talker is multiplied by ``floor + w (1 - r) + w r bins
    meas``, the heads by ``floor + w r + w (1 - r) bins head_meas``. A rejected frame
    teaches the heads alone (the selection rejects the robot's own noise more often than
    speech). Before the head turns the two explain a frame alike and share it; while it
    turns a talker's frames go to the talker and a fan's to the heads. All zeros (a pt2
    stream's first state) reads as uniform. Returns both, normalised."""
    bins = talker.shape[-1]
    talker = torch.where(talker.sum((-2, -1), keepdim=True) > 0, talker, torch.full_like(talker, 0.5 / bins))
    heads = torch.where(heads.sum(-1, keepdim=True) > 0, heads, torch.full_like(heads, 1.0 / bins))
    rows = torch.stack([walk.expand(dt.shape), still_walk.expand(dt.shape)], -1)
    talker = predict_within_sides(talker, rows, torch.zeros_like(rows), yaw, grid,
                                  torch.ones_like(dt), torch.zeros_like(valid))
    talker = mix_rows(talker, dt, speed_tc_s)
    heads = predict(heads.unsqueeze(-2), still_walk.expand(dt.shape).unsqueeze(-1),
                    torch.zeros_like(dt).unsqueeze(-1)).squeeze(-2)
    w = weight.to(talker.dtype).unsqueeze(-1)
    lw, lh = meas * bins, head_meas * bins
    e_t = (talker.sum(-2) * lw).sum(-1)
    e_h = (heads * lh).sum(-1)
    r = (e_t / (e_t + e_h).clamp(min=1e-300)).unsqueeze(-1)
    on = valid.unsqueeze(-1)
    t_new = talker * (floor + w * (1.0 - r) + w * r * lw).unsqueeze(-2)
    t_new = t_new / t_new.sum((-2, -1), keepdim=True).clamp(min=1e-300)
    talker = torch.where(on.unsqueeze(-1), t_new, talker)
    h_new = torch.where(on, heads * (floor + w * r + w * (1.0 - r) * lh), heads * (floor + w * lh))
    heads = h_new / h_new.sum(-1, keepdim=True).clamp(min=1e-300)
    return talker, heads


def side_odds(talker: Tensor, head_az: Tensor, yaw: Tensor, grid: Tensor, kappa: Tensor) -> Tensor:
    """The side filter's front probability for a track at ``head_az (...)`` rad (either
    side) at yaw ``yaw``: the talker belief's mass ``(..., 2, bins)`` near the direction's
    frontal image in the world against its mass near the mirror (von Mises windows of
    concentration ``kappa``): ``(...)``."""
    # NaN where no track is active: any value will do there, the output is masked
    frontal = torch.nan_to_num(frontal_azimuth(head_az))
    b = talker.sum(-2)
    vf = (b * von_mises(grid, wrap_angle(frontal + yaw), kappa)).sum(-1)
    vb = (b * von_mises(grid, wrap_angle(mirror_azimuth(frontal) + yaw), kappa)).sum(-1)
    return vf / (vf + vb).clamp(min=1e-300)


def initial_state(batch: List[int], bins: int = 360, birth_count: int = 3, speeds: int = 1,
                  dtype: torch.dtype = torch.float64) -> List[Tensor]:
    """A stream with no track yet: ``[belief (..., speeds, bins), active, track_id,
    last_s, now_s, cand_head, cand_yaw, cand_s, ego (..., bins), born_s, heard_s,
    side_talker (..., 2, bins), side_heads (..., bins)]``; ``ego`` is the map of the
    robot's own noise over head-frame azimuth, empty at the start; ``born_s`` the time the
    track was born; ``heard_s`` the time of the last rejected frame that held it
    (``support_s``); ``side_talker`` and ``side_heads`` the side filter's beliefs
    (:func:`side_step`), uniform at the start (all zeros reads as uniform too)."""
    shape = list(batch)
    return [torch.full(shape + [speeds, bins], 1.0 / (bins * speeds), dtype=dtype),
            torch.zeros(shape, dtype=torch.bool),
            torch.zeros(shape, dtype=torch.long),
            torch.full(shape, -1e9, dtype=dtype),
            torch.zeros(shape, dtype=dtype),
            torch.zeros(shape + [birth_count], dtype=dtype),
            torch.zeros(shape + [birth_count], dtype=dtype),
            torch.full(shape + [birth_count], -1e9, dtype=dtype),
            torch.zeros(shape + [bins], dtype=dtype),
            torch.zeros(shape, dtype=dtype),
            torch.full(shape, -1e9, dtype=dtype),
            torch.full(shape + [2, bins], 0.5 / bins, dtype=dtype),
            torch.full(shape + [bins], 1.0 / bins, dtype=dtype)]


def _agree(head: Tensor, yaw: Tensor, times: Tensor, now_s: Tensor, window_s: Tensor,
           gate: Tensor) -> Tensor:
    """Whether all the candidates ``(..., n)`` are recent and each agrees with the newest
    (last) in some world direction (either hypothesis of each): ``(...)`` bool."""
    front = wrap_angle(head + yaw)
    back = wrap_angle(mirror_azimuth(head) + yaw)
    d = torch.stack([wrap_angle(front - front[..., -1:]), wrap_angle(front - back[..., -1:]),
                     wrap_angle(back - front[..., -1:]), wrap_angle(back - back[..., -1:])], -1).abs()
    close = d.amin(-1) <= gate.unsqueeze(-1)
    recent = (now_s.unsqueeze(-1) - times) <= window_s.unsqueeze(-1)
    return (close & recent).all(-1)


def _hold(last_s: Tensor, born_s: Tensor, confirm_s: Tensor, hold_s: Tensor, young_hold_s: Tensor,
          dtype: torch.dtype) -> Tensor:
    """How long a track is held after its last measurement: ``hold_s`` once it is
    confirmed (followed for ``confirm_s``), ``min(young_hold_s, hold_s)`` before."""
    return torch.where((last_s - born_s) >= confirm_s, hold_s.to(dtype),
                       torch.minimum(young_hold_s, hold_s).to(dtype))


#: The tracker's searched options, in the order :func:`track_step` takes them after
#: ``grid``, with their :class:`~torchdoa.io.config.Params` fields (``track_`` + name).
TRACK_OPTIONS = ["walk_deg_s", "meas_std_deg", "gate", "birth_window_s", "birth_gate_deg",
                 "min_weight", "hold_s", "max_speed_deg_s", "speed_tc_s", "ego_tc_s", "ego_suppress",
                 "memory", "weight_power", "pause_birth_s", "keep_side", "confirm_s", "young_hold_s",
                 "coast_s", "young_yield", "revive_s", "still_walk_deg_s", "support_s", "axis_reflect",
                 "side_walk_deg_s", "side_own"]


def track_step(state: List[Tensor], time_s: Tensor, head_az: Tensor, weight: Tensor, valid: Tensor,
               yaw: Tensor, grid: Tensor, walk_deg_s: Tensor, meas_std_deg: Tensor, gate: Tensor,
               birth_window_s: Tensor, birth_gate_deg: Tensor, min_weight: Tensor, hold_s: Tensor,
               max_speed_deg_s: Tensor, speed_tc_s: Tensor, ego_tc_s: Tensor, ego_suppress: Tensor,
               memory: Tensor, weight_power: Tensor, pause_birth_s: Tensor, keep_side: Tensor,
               confirm_s: Tensor, young_hold_s: Tensor, coast_s: Tensor, young_yield: Tensor,
               revive_s: Tensor, still_walk_deg_s: Tensor, support_s: Tensor, axis_reflect: Tensor,
               side_walk_deg_s: Tensor, side_own: Tensor, floor: float = 0.02,
               ambiguous: float = 0.2, turn_deg: float = 20.0,
               speech: Optional[Tensor] = None) -> Tuple[List[Tensor], Tensor]:
    """One frame of the tracker.

    Args:
        state: from :func:`initial_state` or the previous step (its belief's ``speeds``
            and candidates' ``birth_count`` fix those two).
        time_s: the frame's time ``(...)``. head_az: the frame's frontal estimate relative
            to the head, rad ``(...)``. weight: its weight in ``[0, 1]`` (confidence)
            ``(...)``. valid: whether it is a measurement at all (a good frame) ``(...)``.
        yaw: the head's yaw, rad ``(...)`` (0 when the head never turns).
        walk_deg_s ... speed_tc_s: the :data:`TRACK_OPTIONS`, tensors that broadcast to
            ``(...)``, so one call steps many parameter sets at once. The motion model:
            each speed of :func:`speed_grid` (up to ``max_speed_deg_s``) moves its share of
            the belief, which also diffuses by ``walk_deg_s`` per square-root second; a
            talker keeps its speed for about ``speed_tc_s`` (the speeds mix towards their
            mean at rate ``1 / speed_tc_s``). ``min_weight``: a candidate for a new talker
            needs at least this weight. ``ego_tc_s``, ``ego_suppress``: the robot's own
            noise stays where it is relative to the head, and the selector rejects it, so
            the frames it rejects build a map of head-frame directions (each frame's two
            hypotheses, weighted by its weight, forgotten with time constant
            ``ego_tc_s``); a measurement's weight is multiplied by ``1 - ego_suppress *
            overlap``, the overlap the map's value (peak 1) where the measurement points.
            ``memory``: a new track's prior is ``1 - memory`` of the uniform and ``memory``
            of the belief before it (world frame), so a talker who comes back to where a
            head turn had placed them keeps the side the turn told apart.
            ``weight_power``: the weight read is ``1 - (1 - weight)^weight_power``, with
            ``weight = 1 - 1 / confidence`` that is ``1 - confidence^-weight_power``: 1
            for PHAT's peak ratios (2-10 on a clear peak), more for a timing whose
            ratios sit near 1 (the learned weighting's, 1.0-1.1), so its clear peaks
            weigh as PHAT's do.
            ``pause_birth_s``: where > 0, a candidate after at least this many seconds
            without an accepted measurement or a candidate is born alone (its own
            likelihood the new track's), not after ``birth_count`` agreeing ones: a turn
            follows a pause, and the robot's own noise rarely passes the selection there.
            ``keep_side``: in ``[0, 1)``, the share of a new track's prior that keeps the
            belief before it's front/back odds at the current yaw (front bins weighted by
            its ``p_front``, back bins by ``1 - p_front``): a talker who moves between
            turns, far from the old track's place, keeps the side a head turn had told
            apart, where ``memory`` keeps only the old place itself.
            ``confirm_s``, ``young_hold_s``: a track is young until it has been followed
            for ``confirm_s`` (its last accepted measurement at least that long after its
            birth), and a young track is held ``min(young_hold_s, hold_s)`` after its last
            measurement instead of ``hold_s``: a short burst of a foley sound that passes
            the selection starts a track, and without this it is held as long as a
            talker's; ``confirm_s = 0`` (the default) confirms every track at its birth.
            ``coast_s``: where > 0, the speeds move the belief only up to ``coast_s``
            after the last accepted measurement (the part of each step's interval before
            then); after that the track holds its place, so a walker who stops talking is
            held where they were heard, not carried on at their speed through the pause.
            0 (the default): the speeds move it whatever the pause.
            ``young_yield``: where > 0, a young track (see ``confirm_s``) yields to a
            candidate elsewhere: the candidate is born alone, as after a pause, instead of
            waiting for ``birth_count`` agreeing ones. A young track is most often a
            foley burst between turns, and the next turn's first frame is as much
            evidence of a talker as the burst's was; a confirmed track is replaced only
            by agreeing candidates, as before. 0 (the default): off.
            ``revive_s``: where > 0, a track that was dropped (a young track after
            ``young_hold_s``) revives, with its id and its age, on a measurement its
            belief expects (the ``gate``) within ``revive_s`` of its last one: a talker
            whose frames pass the selection sparsely is one track that becomes
            confirmed, not a string of young ones each dropped between frames; the
            dropped time stays inactive, so a burst that does not recur costs nothing
            more. 0 (the default): off.
            ``still_walk_deg_s``: where > 0, the belief's speed-0 row (the middle one of
            :func:`speed_grid`; with two rows of speed 0, the second) is a talker standing
            still, whose random walk is this instead of ``walk_deg_s``, and the speeds
            mix with it as they mix with each other: a talker who stands still is
            followed by a belief that stays put, so the front-back odds a head turn gave
            do not leak across the interaural axis where the two hypotheses lie close,
            while the other rows follow a walker. 0 (the default): off.
            ``support_s``: where > 0, a frame the selection rejected (``valid`` false)
            that the active track expects (its predicted likelihood at least ``gate``
            times the uniform's, its weight at least ``min_weight``), within
            ``support_s`` of the track's last accepted measurement, holds the track as an
            accepted one would (the hold, young or confirmed, counts from it) without
            moving its belief, confirming it or counting for a revival: a talker whose
            frames pass the selection sparsely, as under the robot's motors, is still
            heard between them, where a foley burst that passed is not heard again. The
            bound keeps a noise fixed at the track's ITD (a fan behind a talker in front)
            from holding it for ever. 0 (the default): off.
            ``axis_reflect``: in ``[0, 1]``, the share of the belief that the motion model
            would carry across the interaural axis (the head's +-90 degrees at this frame's
            yaw) which it keeps on its own side instead, mirrored back with its speed
            reversed (:func:`predict_within_sides`). With the head still, a path that
            crosses the axis and its mirror that turns back there give the same ITD at
            every frame, so no frame tells them apart; 0 lets the random walk and the
            speeds decide, which carries the front-back odds a head turn told across the
            axis within seconds where a talker stands near it; 1 keeps them until another
            turn tells them again. A belief the same on both sides (a head that never
            turned) moves the same either way. 0 (the default): off.
            ``side_walk_deg_s``: where > 0, the side filter (:func:`side_step`) chooses the
            track's side: a talker belief over world azimuth that is never reset between
            tracks (a row walking by ``walk_deg_s`` and a still one walking by this),
            beside a belief of sources fixed to the head (walking by this too) that the
            rejected frames teach as well, each selected frame shared between them by
            what each expects. While the head turns, a talker's reading moves by the turn
            and a fan's or a servo's in the head stays put, so the talker belief keeps the
            talker's side however the tracks came and went. The track's azimuth is put on
            the side the talker belief favours at its two hypotheses, and ``p_front`` is
            that belief's odds there, where they are better than 55:45 either way; else
            (a head that never turned) the track is as without it. 0 (the default): off.
            ``side_own``: in ``[0, 1]``, how much of the track's own front/back odds the
            side filter's are multiplied by where it tells the side: ``p_side p_own^k /
            (p_side p_own^k + (1 - p_side) (1 - p_own)^k)``. 0 (the default): the side
            filter's odds alone, which override a track that is sure of its side; 1: both
            filters' odds as evidence, so a walker's track, whose speeds follow the
            talker where the side filter's talker belief (a random walk and a still row,
            no speeds) loses them, keeps the side it is sure of.
        speech: where given, ``(...)`` bool, the selector's speech detector's say on the
            frame (e.g. silero-vad's, kept or not): only a rejected frame it calls speech
            holds the track (``support_s``), so a non-speech sound that keeps pointing
            where a burst of it passed the selection does not. None: every frame may.

    Returns:
        The new state, and ``(..., 6)`` outputs in :data:`TRACK_COLUMNS` order (degrees;
        the azimuth and its std are NaN and ``p_front`` 0.5 while no track is active).
        ``turn_request_deg``: while the track is active and front and back are both
        still likely (``p_front`` between ``ambiguous`` and ``1 - ambiguous``), how far
        to turn the head to tell them apart: ``turn_deg`` (Two!Ears turns about 20)
        toward the talker's side, positive to the left, else 0.
    """
    belief, active, track_id, last_s, now_s, cand_head, cand_yaw, cand_s, ego, born_s, heard_s = state[:11]
    side_talker, side_heads = state[11], state[12]
    dtype = belief.dtype
    # young before this frame's measurement can confirm it
    yields = (young_yield > 0) & active & ((last_s - born_s) < confirm_s)
    speeds, bins = belief.shape[-2], belief.shape[-1]
    t = time_s.to(dtype)
    a = head_az.to(dtype)
    y = yaw.to(dtype)
    dt = (t - now_s).clamp(min=0.0)
    velocity = speed_grid(speeds, max_speed_deg_s.to(dtype))
    # the share of the interval the talker is taken to keep walking
    coast = coast_s.to(dtype)
    moving = torch.where(coast > 0, (torch.minimum(t, last_s + coast) - now_s).clamp(min=0.0), dt)
    # each row's random walk over the interval (..., speeds): the still row's its own
    # where there is one
    root = torch.sqrt(dt)
    still_row = (torch.arange(speeds) == speeds // 2) & (still_walk_deg_s > 0).unsqueeze(-1)
    walk = torch.where(still_row, (torch.deg2rad(still_walk_deg_s.to(dtype)) * root).unsqueeze(-1),
                       (torch.deg2rad(walk_deg_s.to(dtype)) * root).unsqueeze(-1))
    shift = velocity * moving.unsqueeze(-1)
    reflect = axis_reflect.to(dtype).clamp(0.0, 1.0)
    # the second spread only where some parameter set reflects (under torch.export,
    # which cannot branch on data, always: R = 0 gives the same result)
    if torch.compiler.is_compiling() or bool((reflect > 0).any()):
        belief = predict_within_sides(belief, walk, shift, y, grid, reflect, max_speed_deg_s > 0)
    else:
        belief = predict(belief, walk, shift)
    if speeds > 1:
        belief = mix_rows(belief, dt, speed_tc_s)
    kappa = 1.0 / torch.deg2rad(meas_std_deg.to(dtype)) ** 2
    meas = both_hypotheses(grid, a, y, kappa)
    # predicted likelihood over the uniform's
    expected = (belief.sum(-2) * meas).sum(-1) * bins
    w_frame = 1.0 - (1.0 - weight.to(dtype).clamp(0.0, 1.0)) ** weight_power.to(dtype)
    # the ego-noise map, in the head frame: what the rejected frames pointed at
    head_meas = both_hypotheses(grid, a, torch.zeros_like(a), kappa)
    peak = ego.amax(-1).clamp(min=1e-300)
    overlap = ((ego * head_meas).sum(-1) / peak).clamp(0.0, 1.0)
    w = w_frame * (1.0 - ego_suppress.to(dtype) * overlap)
    forget = torch.exp(-dt / ego_tc_s).unsqueeze(-1)
    rejected = (~valid).to(dtype) * w_frame
    ego = forget * ego + (1.0 - forget) * rejected.unsqueeze(-1) * head_meas * bins
    side_walk = side_walk_deg_s.to(dtype)
    sided = torch.compiler.is_compiling() or bool((side_walk > 0).any())
    if sided:
        side_talker, side_heads = side_step(side_talker, side_heads, meas, head_meas, w_frame, valid, y, grid,
                                            torch.deg2rad(walk_deg_s.to(dtype)) * root,
                                            torch.deg2rad(side_walk) * root, dt, speed_tc_s, floor)
    revive = (revive_s > 0) & ~active & (track_id > 0) & ((t - last_s) <= revive_s)
    accept = valid & (active | revive) & (expected >= gate)
    # a rejected frame the live track expects holds it (support_s); the hold it must still
    # be within is the one before this frame, the track's age as it was
    held = _hold(last_s, born_s, confirm_s, hold_s, young_hold_s, dtype)
    seen = torch.maximum(last_s, heard_s)
    support = ((support_s > 0) & ~valid & active & (expected >= gate) & (w >= min_weight)
               & ((t - last_s) <= support_s) & ((t - seen) <= held))
    if speech is not None:
        support = support & speech
    heard_s = torch.where(support, t, heard_s)
    # the pause before this frame, read before this frame's measurement is kept
    quiet = t - torch.maximum(last_s, cand_s[..., -1])
    after_pause = (pause_birth_s > 0) & (quiet >= pause_birth_s)
    updated = belief * (floor + w.unsqueeze(-1) * meas * bins).unsqueeze(-2)
    updated = updated / updated.sum((-2, -1), keepdim=True).clamp(min=1e-300)
    belief = torch.where(accept.unsqueeze(-1).unsqueeze(-1), updated, belief)
    last_s = torch.where(accept, t, last_s)
    # anything confident the track does not explain is a candidate for a (new) talker
    candidate = (valid & ~accept & (w >= min_weight)).unsqueeze(-1)
    cand_head = torch.where(candidate, torch.cat([cand_head[..., 1:], a.unsqueeze(-1)], -1), cand_head)
    cand_yaw = torch.where(candidate, torch.cat([cand_yaw[..., 1:], y.unsqueeze(-1)], -1), cand_yaw)
    cand_s = torch.where(candidate, torch.cat([cand_s[..., 1:], t.unsqueeze(-1)], -1), cand_s)
    agreed = _agree(cand_head, cand_yaw, cand_s, t, birth_window_s, torch.deg2rad(birth_gate_deg))
    born = candidate.squeeze(-1) & (agreed | after_pause | yields)
    # born alone: the older candidates (from before the pause) are not its evidence
    alone = (born & ~agreed).unsqueeze(-1)
    # a new track: the product of its candidates' likelihoods, each at its own yaw, at
    # every speed alike. Births are rare, and this is a third of a step's work: a step
    # skips it when nothing is born (the same result, a shorter worst chunk), except
    # under torch.export (the pt2 module), which cannot branch on data.
    if torch.compiler.is_compiling() or bool(born.any()):
        before = belief.sum(-2)
        m = memory.to(dtype).unsqueeze(-1)
        fresh = (1.0 - m) / bins + m * before
        in_front = front_bins(grid, y)
        p_old = (before * in_front).sum(-1)
        k = keep_side.to(dtype).unsqueeze(-1)
        side = torch.where(in_front, p_old.unsqueeze(-1), 1.0 - p_old.unsqueeze(-1))
        fresh = fresh * (1.0 - k + 2.0 * k * side)
        n = cand_head.shape[-1]
        for j in range(n):
            lik = floor + bins * both_hypotheses(grid, cand_head[..., j], cand_yaw[..., j], kappa)
            if j < n - 1:
                lik = torch.where(alone, torch.ones_like(lik), lik)
            fresh = fresh * lik
            fresh = fresh / fresh.sum(-1, keepdim=True)
        fresh = fresh.unsqueeze(-2).expand_as(belief) / speeds
        belief = torch.where(born.unsqueeze(-1).unsqueeze(-1), fresh, belief)
    track_id = torch.where(born, track_id + 1, track_id)
    last_s = torch.where(born, t, last_s)
    cand_s = torch.where(born.unsqueeze(-1), torch.full_like(cand_s, -1e9), cand_s)
    born_s = torch.where(born, t, born_s)
    hold = _hold(last_s, born_s, confirm_s, hold_s, young_hold_s, dtype)
    # a new track's last_s is now, past any heard_s before it, so the max needs no reset
    active = (active | born | accept) & ((t - torch.maximum(last_s, heard_s)) <= hold)
    az, std, p_front = track_summary(belief.sum(-2), grid, y)
    if sided:
        p_side = side_odds(side_talker, az, y, grid, kappa)
        # the filter overrides the track's side only where it holds one at better than
        # 55:45: with the head still its two sides stay equal but for rounding, which
        # grows to 1e-8 over a minute where the belief sits at the axis
        told = (side_walk > 0) & ((p_side - 0.5).abs() > 0.05)
        k = side_own.to(dtype)
        joint = p_side * p_front ** k
        joint = joint / (joint + (1.0 - p_side) * (1.0 - p_front) ** k).clamp(min=1e-300)
        # k = 0 exactly as the side filter alone, not through the rounding of the formula
        p_told = torch.where(k > 0, joint, p_side)
        front = az.abs() < math.pi / 2
        flip = told & ((p_told > 0.5) != front)
        az = torch.where(flip, wrap_angle(mirror_azimuth(az)), az)
        p_front = torch.where(told, p_told, p_front)
    nan = torch.full_like(az, math.nan)
    unsure = active & (p_front > ambiguous) & (p_front < 1.0 - ambiguous)
    side = torch.where(az >= 0, torch.ones_like(az), -torch.ones_like(az))
    out = torch.stack([torch.where(active, torch.rad2deg(az), nan),
                       torch.where(active, torch.rad2deg(std), nan),
                       torch.where(active, track_id, torch.zeros_like(track_id)).to(dtype),
                       torch.where(active, p_front, torch.full_like(p_front, 0.5)),
                       active.to(dtype),
                       torch.where(unsure, turn_deg * side, torch.zeros_like(az))], -1)
    state = [belief, active, track_id, last_s, t, cand_head, cand_yaw, cand_s, ego, born_s, heard_s,
             side_talker, side_heads]
    return state, out


#: The options' values when none is given (the :class:`~torchdoa.io.config.Params` defaults).
DEFAULT_OPTIONS = {"walk_deg_s": 12.0, "meas_std_deg": 8.0, "gate": 3.0, "birth_window_s": 1.5,
                   "birth_gate_deg": 15.0, "min_weight": 0.3, "hold_s": 5.0,
                   "max_speed_deg_s": 0.0, "speed_tc_s": 2.0, "ego_tc_s": 30.0, "ego_suppress": 0.0,
                   "memory": 0.0, "weight_power": 1.0, "pause_birth_s": 0.0,
                   "keep_side": 0.0, "confirm_s": 0.0, "young_hold_s": 1.0, "coast_s": 0.0,
                   "young_yield": 0.0, "revive_s": 0.0, "still_walk_deg_s": 0.0, "support_s": 0.0,
                   "axis_reflect": 0.0, "side_walk_deg_s": 0.0, "side_own": 0.0}


def run_tracker(times: Tensor, head_az: Tensor, weight: Tensor, valid: Tensor, yaw: Tensor,
                bins: int = 360, birth_count: int = 3, speeds: int = 1,
                speech: Optional[Tensor] = None, **options) -> Tensor:
    """The tracker over whole sequences: inputs ``(..., frames)`` (rad, s; ``speech``
    bool or None, :func:`track_step`'s), outputs ``(..., frames, 6)`` in
    :data:`TRACK_COLUMNS` order, frame by frame as a stream would give them.
    ``options``: any of :data:`TRACK_OPTIONS` (floats, or tensors that broadcast against
    the batch ``(...)``: many parameter sets in one run), the others at
    :data:`DEFAULT_OPTIONS`; and ``floor``, ``ambiguous``, ``turn_deg``."""
    unknown = set(options) - set(TRACK_OPTIONS) - {"floor", "ambiguous", "turn_deg"}
    if unknown:
        raise TypeError(f"run_tracker: unknown options {sorted(unknown)}")
    extra = {k: options[k] for k in ("floor", "ambiguous", "turn_deg") if k in options}
    opts = [torch.as_tensor(options.get(k, DEFAULT_OPTIONS[k]), dtype=torch.float64) for k in TRACK_OPTIONS]
    batch = torch.broadcast_shapes(times.shape[:-1], *(o.shape for o in opts))
    inputs = [x.expand(batch + x.shape[-1:]) for x in (times, head_az, weight, valid, yaw)]
    heard = None if speech is None else speech.bool().expand(batch + speech.shape[-1:])
    grid = bin_centres(bins)
    state = initial_state(list(batch), bins, birth_count, speeds)
    outs = []
    for i in range(times.shape[-1]):
        state, out = track_step(state, *(x[..., i] for x in inputs), grid, *opts, **extra,
                                speech=None if heard is None else heard[..., i])
        outs.append(out)
    return torch.stack(outs, -2)
