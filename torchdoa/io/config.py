"""The pipeline's parameter record and the search space, read from and written to TOML."""
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import tomli_w
import tomllib

from ..functional.head import MODELS
from ..selectors import SELECTORS
from ..selectors.confidence import check_confidence_timing
from ..selectors.gated import MIN_CONFIDENCE, MIN_SPEECH_PROBABILITY
from ..weightings import WEIGHTINGS
from ..weightings.sure_phat import check_disagree_confidence, check_switch_confidence


@dataclass(frozen=True)
class Params:
    """One parameter set of the pipeline. The defaults are the paper's Table 5."""

    voice: str = "srmr"
    timing: str = "phat"
    frame_s: float = 0.34
    step: float = 0.90
    low: float = 1.5
    high: float = 7.0
    ear_distance_m: float = 0.18
    c: float = 343.0
    head: str = "woodworth"
    scot_width: int = 4
    # The FFT timings (all but xcorr): the band of frequencies their correlation sums, in Hz
    # (max_freq_hz 0: up to the Nyquist frequency); the whole band by default, as METHOD.md.
    min_freq_hz: float = 0.0
    max_freq_hz: float = 0.0
    # srmr_causal and learned: the length of the window ending with each frame.
    history_s: float = 0.5
    # learned: path of a saved selector; empty means the one shipped in the package.
    selector_model: str = ""
    # phat_beta: the GCC exponent of each of B equal-width frequency bands.
    phat_beta: tuple = ()
    # confidence: the correlation whose peak ratio the selector reads (xcorr, cc, phat, scot;
    # own: the timing method's, the track's confidence column).
    confidence_timing: str = "phat"
    # srmr+confidence, learned+confidence: the confidence a kept frame must exceed.
    min_confidence: float = MIN_CONFIDENCE
    # srmr+silero, srmr+confidence+silero: the silero-vad speech probability a kept frame must exceed.
    min_speech_probability: float = MIN_SPEECH_PROBABILITY
    # noise_subtracted_phat, snr_weighted_phat, whitened_gcc: the causal noise estimate
    # (functional/noise.py): its time constant in seconds of noise frames, the
    # minimum-statistics window in seconds, and how far above the window's lowest frame
    # power a frame still counts as noise.
    noise_tc_s: float = 1.0
    noise_window_s: float = 2.0
    noise_margin: float = 1.5
    # snr_weighted_phat: the lowest gain of a bin and the over-subtraction beta of
    # max(1 - beta / SNR, floor); whitened_gcc: the diagonal loading.
    snr_floor: float = 0.0
    snr_oversubtraction: float = 3.0
    whiten_loading: float = 0.01
    # learned_phat: path of a saved band-weighting network; empty means the packaged one.
    weighting_model: str = ""
    # learned_phat: the least weight of a band, w' = band_floor + (1 - band_floor) w (0: the
    # network's weights; 1: plain PHAT), applied to the network's output, not in training.
    band_floor: float = 0.0
    # learned_phat: beta > 0 scales each band's floor by max(1 - beta N / P, 0) against the
    # noise estimate, so a band a steady noise explains gets none (0: the floor alike).
    band_floor_snr: float = 0.0
    # agree_phat_<timing>: PHAT's correlation where its peak lag is within this many lags
    # of the timing's (1: the same lag or its neighbour, one peak), the timing's elsewhere.
    agree_lags: int = 1
    # phat_or_<timing>, agree_phat_<timing>: the confidence they report (the track's column,
    # what an own gate reads): "chosen", the peak ratio of the correlation taken; "base", the
    # timing's own on every frame.
    switch_confidence: str = "chosen"
    # agree_phat_<timing>: a frame where the two disagree reports 1 + s (r - 1) for its
    # confidence r, so a gate asks more of a frame only the timing supports (1: as it is).
    disagree_confidence: float = 1.0
    # <timing>+integrated: the time constant of the sum of confident frames' correlations.
    integrate_tc_s: float = 1.0
    # The talker tracker (functional/tracking.py): hold through pauses, random walk of a
    # walking talker, measurement spread, gate (predicted likelihood over the uniform's),
    # and birth (this many confident candidates within the window and the gate).
    track: bool = False  # estimate and evaluate run the tracker as with --track
    track_hold_s: float = 5.0
    track_walk_deg_s: float = 12.0
    track_meas_std_deg: float = 8.0
    track_gate: float = 3.0
    track_birth_count: int = 3
    track_birth_window_s: float = 1.5
    track_birth_gate_deg: float = 15.0
    track_min_weight: float = 0.3
    # A constant-velocity model: the belief is kept at track_speeds angular speeds up to
    # this (0: a random walk alone, one speed), each kept for about track_speed_tc_s.
    track_max_speed_deg_s: float = 0.0
    track_speed_tc_s: float = 2.0
    track_speeds: int = 9
    # Ego-noise suppression: the rejected frames' head-frame directions, forgotten with this
    # time constant, lower a measurement's weight by ego_suppress times their overlap (0: off).
    track_ego_tc_s: float = 30.0
    track_ego_suppress: float = 0.0
    # A new track's prior: this share of the belief before it (a head turn's front-back
    # evidence outlives the track), the rest uniform.
    track_memory: float = 0.0
    # A measurement's weight in the tracker is 1 - confidence^-track_weight_power (1: PHAT's
    # peak ratios; more for a timing whose ratios sit near 1, such as learned_phat's).
    track_weight_power: float = 1.0
    # Where > 0: a tracker candidate after at least this many seconds without a measurement
    # is born alone (a turn's first frame), not after track_birth_count agreeing ones.
    track_pause_birth_s: float = 0.0
    # In [0, 1): the share of a new track's prior that keeps the old track's front/back odds.
    track_keep_side: float = 0.0
    # A track followed for less than track_confirm_s is young and held track_young_hold_s
    # (at most track_hold_s) after its last measurement (0: every track confirmed at birth).
    track_confirm_s: float = 0.0
    track_young_hold_s: float = 1.0
    # Where > 0: the constant-velocity model moves a track only this long after its last
    # accepted measurement, then holds its place through the pause (0: no limit).
    track_coast_s: float = 0.0
    # Where > 0: a young track (track_confirm_s) yields to a confident frame elsewhere,
    # which starts a new track alone (0: off; a young track is replaced as any other).
    track_young_yield: float = 0.0
    # Where > 0: a dropped track revives, with its id and age, on a measurement it expects
    # within this many seconds of its last one (0: off).
    track_revive_s: float = 0.0
    # Where > 0: the belief keeps a still mode (speed 0) whose random walk is this, beside
    # the moving rows of track_walk_deg_s (0: off).
    track_still_walk_deg_s: float = 0.0
    # Where > 0: a frame the selection rejected that the track expects holds it (as a
    # measurement would, its belief unmoved) up to this many seconds after its last
    # accepted measurement (0: off).
    track_support_s: float = 0.0
    # In [0, 1]: the share of the belief the motion model would carry across the
    # interaural axis that it keeps on its side instead, so the front-back odds a head
    # turn told last until the next turn (0: off).
    track_axis_reflect: float = 0.0
    # deg/sqrt(s): where > 0, the side filter chooses the track's side: a talker belief
    # never reset between tracks beside a belief of sources fixed to the head, with this
    # random walk for the talker's still row and for those sources (0: off).
    track_side_walk_deg_s: float = 0.0
    # In [0, 1]: how much of the track's own front/back odds the side filter's are
    # multiplied by where it tells the side (0: the side filter's alone; 1: both as
    # evidence, so a walker's track that is sure of its side keeps it).
    track_side_own: float = 0.0
    # The streaming module's chunks a frame's work is spread over (core/streaming.py): 1
    # all in the chunk that completes the frame; 2 its timing there and its selection in
    # the next chunk; 3 the tracker in the chunk after that. Each stage delays the rows
    # by one chunk; the rows themselves are the same. Offline it changes nothing.
    stream_stages: int = 1

    def __post_init__(self):
        object.__setattr__(self, "phat_beta", tuple(float(b) for b in self.phat_beta))
        # The registries, so a method registered by the user is a valid choice too.
        if self.voice not in SELECTORS:
            raise ValueError(f"voice must be one of {tuple(SELECTORS)}, got {self.voice!r}")
        if self.timing not in WEIGHTINGS:
            raise ValueError(f"timing must be one of {tuple(WEIGHTINGS)}, got {self.timing!r}")
        if self.head not in MODELS:
            raise ValueError(f"head must be one of {MODELS}, got {self.head!r}")
        for name in ("frame_s", "step", "ear_distance_m", "c", "noise_tc_s", "noise_window_s",
                     "whiten_loading", "snr_oversubtraction", "integrate_tc_s", "track_hold_s",
                     "track_walk_deg_s", "track_meas_std_deg", "track_gate", "track_birth_window_s",
                     "track_birth_gate_deg", "track_speed_tc_s", "track_ego_tc_s", "track_weight_power"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ValueError(f"low and high must be finite, got {self.low}, {self.high}")
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        if not isinstance(self.track, bool):
            raise ValueError(f"track must be true or false, got {self.track!r}")
        if not (isinstance(self.track_birth_count, int) and self.track_birth_count >= 1):
            raise ValueError(f"track_birth_count must be a positive integer, got {self.track_birth_count!r}")
        if not (isinstance(self.track_speeds, int) and self.track_speeds >= 3 and self.track_speeds % 2):
            raise ValueError(f"track_speeds must be an odd integer >= 3, got {self.track_speeds!r}")
        if not self.track_max_speed_deg_s >= 0.0:
            raise ValueError(f"track_max_speed_deg_s must be >= 0, got {self.track_max_speed_deg_s!r}")
        if not (math.isfinite(self.track_pause_birth_s) and self.track_pause_birth_s >= 0.0):
            raise ValueError(f"track_pause_birth_s must be >= 0 (0: off), got {self.track_pause_birth_s!r}")
        for name in ("track_confirm_s", "track_young_hold_s", "track_coast_s", "track_young_yield",
                     "track_revive_s", "track_still_walk_deg_s", "track_support_s", "track_side_walk_deg_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")
        if not (isinstance(self.stream_stages, int) and 1 <= self.stream_stages <= 3):
            raise ValueError(f"stream_stages must be 1, 2 or 3, got {self.stream_stages!r}")
        if not 0.0 <= self.track_keep_side < 1.0:
            raise ValueError(f"track_keep_side must be in [0, 1), got {self.track_keep_side!r}")
        if not 0.0 <= self.track_axis_reflect <= 1.0:
            raise ValueError(f"track_axis_reflect must be in [0, 1], got {self.track_axis_reflect!r}")
        if not 0.0 <= self.track_side_own <= 1.0:
            raise ValueError(f"track_side_own must be in [0, 1], got {self.track_side_own!r}")
        if not 0.0 <= self.track_memory < 1.0:
            raise ValueError(f"track_memory must be in [0, 1), got {self.track_memory!r}")
        if not 0.0 <= self.track_ego_suppress <= 1.0:
            raise ValueError(f"track_ego_suppress must be in [0, 1], got {self.track_ego_suppress!r}")
        if not 0.0 <= self.band_floor <= 1.0:
            raise ValueError(f"band_floor must be in [0, 1], got {self.band_floor!r}")
        if not (math.isfinite(self.band_floor_snr) and self.band_floor_snr >= 0.0):
            raise ValueError(f"band_floor_snr must be a number >= 0, got {self.band_floor_snr!r}")
        if not 0.0 <= self.track_min_weight <= 1.0:
            raise ValueError(f"track_min_weight must be in [0, 1], got {self.track_min_weight!r}")
        if self.agree_lags < 0:
            raise ValueError(f"agree_lags must be >= 0, got {self.agree_lags}")
        if self.scot_width < 0:
            raise ValueError(f"scot_width must be >= 0, got {self.scot_width}")
        for name in ("min_freq_hz", "max_freq_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")
        if self.max_freq_hz and self.max_freq_hz <= self.min_freq_hz:
            raise ValueError(f"max_freq_hz ({self.max_freq_hz:g}) must be above min_freq_hz "
                             f"({self.min_freq_hz:g}), or 0 for the Nyquist frequency")
        if not (math.isfinite(self.history_s) and self.history_s > 0):
            raise ValueError(f"history_s must be a positive number, got {self.history_s!r}")
        if self.timing == "phat_beta" and not self.phat_beta:
            raise ValueError("timing phat_beta needs its band exponents phat_beta (a list)")
        if not (math.isfinite(self.min_confidence) and self.min_confidence >= 1.0):
            raise ValueError(f"min_confidence must be a number >= 1 (the peak ratio's floor), "
                             f"got {self.min_confidence!r}")
        if not 0.0 <= self.min_speech_probability < 1.0:
            raise ValueError(f"min_speech_probability must be in [0, 1) (silero-vad's probability), "
                             f"got {self.min_speech_probability!r}")
        check_confidence_timing(self.confidence_timing)
        check_switch_confidence(self.switch_confidence)
        check_disagree_confidence(self.disagree_confidence)
        if not (math.isfinite(self.noise_margin) and self.noise_margin >= 1.0):
            raise ValueError(f"noise_margin must be a number >= 1, got {self.noise_margin!r}")
        if not (math.isfinite(self.snr_floor) and 0.0 <= self.snr_floor <= 1.0):
            raise ValueError(f"snr_floor must be in [0, 1], got {self.snr_floor!r}")
        if not all(math.isfinite(b) for b in self.phat_beta):
            raise ValueError(f"phat_beta must be finite, got {self.phat_beta}")

    def to_dict(self) -> Dict:
        d = asdict(self)
        d["phat_beta"] = list(self.phat_beta)
        return d

    @classmethod
    def from_dict(cls, data: Dict) -> "Params":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)}; known: {sorted(known)}")
        return cls(**data)

    def replace(self, **changes) -> "Params":
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


def read_toml(path: Union[str, Path], what: str = "config") -> Dict:
    """A TOML file's table, with errors that name the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ValueError(f"{path}: {what} file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from exc


def params_table(path: Union[str, Path]) -> Dict:
    """The parameter keys of a config TOML (under ``[params]`` or at the top level)."""
    data = read_toml(path)
    return data.get("params", data)


def params_from_table(table: Dict, path: Union[str, Path]) -> Params:
    """:class:`Params` of a :func:`params_table`, its errors naming the file."""
    try:
        return Params.from_dict(table)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from exc


def load_params(path: Union[str, Path], ear_distance_m: Optional[float] = None) -> Params:
    """Read a parameter TOML (the keys of :class:`Params`, optionally under ``[params]``);
    ``ear_distance_m``: the ear distance (m) where the file sets none, e.g. the head's or
    the dataset's, as a config written without one means."""
    table = params_table(path)
    params = params_from_table(table, path)
    if ear_distance_m is not None and "ear_distance_m" not in table:
        params = params.replace(ear_distance_m=ear_distance_m)
    return params


def save_params(params: Params, path: Union[str, Path], comment: str = "",
                omit: Sequence[str] = ()) -> None:
    """``params`` as a TOML ``[params]`` table, ``comment`` above it as ``#`` lines;
    the fields ``omit`` are left out (read back at their defaults, or, for the ear
    distance, from the dataset)."""
    text = tomli_w.dumps({"params": {k: v for k, v in params.to_dict().items() if k not in omit}})
    if comment:
        text = "".join(f"# {line}\n" for line in comment.splitlines()) + text
    Path(path).write_text(text)


def _grid(lo: float, hi: float, step: float) -> List[float]:
    n = int(round((hi - lo) / step))
    return [round(lo + i * step, 10) for i in range(n + 1)]


@dataclass(frozen=True)
class SearchSpace:
    """Table 2: grid values and TPE priors."""

    voice: tuple = ("srmr", "po")
    timing: tuple = ("xcorr", "phat", "scot")
    frame_s: tuple = (0.10, 1.00, 0.05)
    step: tuple = (0.10, 1.00, 0.05)
    low: tuple = (1.0, 10.0, 0.1)
    high: tuple = (3.0, 14.0, 0.1)
    low_prior: tuple = (3.0, 3.0)
    high_prior: tuple = (10.0, 3.0)
    # TPE: the options of the methods (fields of Params), each (name, min, max, log):
    # drawn uniform (log-uniform with log) on [min, max] in the trials whose timing or
    # voice declares it, e.g. the noise estimate's time constant.
    options: tuple = ()

    def __post_init__(self):
        known = {f.name for f in fields(Params)}
        opts = []
        for opt in self.options:
            name, lo, hi, log = opt
            if name not in known or name in ("frame_s", "step", "low", "high"):
                raise ValueError(f"search option {name!r} is not a method's parameter; "
                                 f"known: {sorted(known)}")
            if not (isinstance(getattr(Params(), name), float) and 0 <= lo < hi
                    and math.isfinite(hi)):
                raise ValueError(f"search option {name}: a float parameter with "
                                 f"0 <= min < max, got {name} {lo}..{hi}")
            if log and lo <= 0:
                raise ValueError(f"search option {name}: a log range needs min > 0")
            opts.append((str(name), float(lo), float(hi), bool(log)))
        object.__setattr__(self, "options", tuple(opts))

    def grid(self, name: str) -> List[float]:
        return _grid(*getattr(self, name))

    def n_combinations(self) -> int:
        lows, highs = self.grid("low"), self.grid("high")
        pairs = sum(1 for lo in lows for hi in highs if lo < hi)
        return (len(self.voice) * len(self.timing) * len(self.grid("frame_s"))
                * len(self.grid("step")) * pairs)


def load_space(path: Union[str, Path]) -> SearchSpace:
    """Read a search-space TOML such as ``configs/table2.toml``."""
    data = read_toml(path, "search-space")
    grid = data.get("grid", {})
    prior = data.get("tpe", {})
    kw = {}
    for key in ("voice", "timing"):
        if key in grid:
            kw[key] = tuple(grid[key])
    for key in ("frame_s", "step", "low", "high"):
        if key in grid:
            g = grid[key]
            kw[key] = (float(g["min"]), float(g["max"]), float(g["step"]))
    if "low" in prior:
        kw["low_prior"] = (float(prior["low"]["mean"]), float(prior["low"]["std"]))
    if "high" in prior:
        kw["high_prior"] = (float(prior["high"]["mean"]), float(prior["high"]["std"]))
    try:
        kw["options"] = tuple((name, r["min"], r["max"], bool(r.get("log", False)))
                              for name, r in prior.get("options", {}).items())
        return SearchSpace(**kw)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: [tpe.options]: {exc}") from exc
