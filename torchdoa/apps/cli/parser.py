"""What the commands share: the parameter flags, the parent parsers, the example
dataset fallback, and the top-level parser and ``main``."""
import argparse
import os
import sys
from pathlib import Path
from typing import Optional

from ...io.config import Params, params_from_table, params_table
from ...io.dataset import Dataset, DatasetError, example_path, load_dataset

DESCRIPTION = """torchdoa: where a talker is, from the two microphones of a robot head.

Evaluate, tune and stream the binaural DOA pipeline of Barot, Mombaur and MacDonald.
Without a dataset argument the commands use the small example dataset in the package.

example:  torchdoa evaluate --config configs/paper_best.toml --calibrate --plot-dir out
"""

OBJECTIVE_NAMES = ("classification", "doa", "joint", "joint_reg")

PARAM_FLAGS = {
    # flag: (field, type, help)
    "--voice": ("voice", str, "frame selection: srmr, po, po_literal, srmr_causal, learned, "
                "silero, confidence, srmr+confidence, learned+confidence, srmr+silero or "
                "srmr+confidence+silero"),
    "--timing": ("timing", str, "ITD method: xcorr, cc, phat, scot, phat_beta, "
                 "noise_subtracted_phat, snr_weighted_phat, whitened_gcc, learned_phat, "
                 "phat, whitened_gcc... +integrated, or phat_or_learned_phat, "
                 "phat_or_whitened_gcc, phat_or_snr_weighted_phat (PHAT where its peak "
                 "ratio exceeds --min-confidence)"),
    "--frame": ("frame_s", float, "frame size in seconds"),
    "--step": ("step", float, "hop as a fraction of the frame"),
    "--low": ("low", float, "low threshold of the ratio"),
    "--high": ("high", float, "high threshold of the ratio"),
    "--ear-distance": ("ear_distance_m", float, "ear distance D in metres"),
    "--head": ("head", str, "head model: woodworth or free_field"),
    "--speed-of-sound": ("c", float, "speed of sound in m/s"),
    "--scot-width": ("scot_width", int, "SCOT smoothing half-width in bins"),
    "--min-freq": ("min_freq_hz", float, "the FFT timings' correlation sums the bins from this "
                   "frequency in Hz (default 0; xcorr stays broadband, cc is its band-limited form)"),
    "--max-freq": ("max_freq_hz", float, "... up to this frequency in Hz (default 0: Nyquist); "
                   "e.g. 8000 for speech recorded at 48 kHz, where PHAT's empty upper bins "
                   "add only noise"),
    "--history": ("history_s", float, "window of srmr_causal and learned in seconds"),
    "--selector-model": ("selector_model", str, "learned selector file (default: packaged)"),
    "--min-confidence": ("min_confidence", float,
                         "srmr+confidence, learned+confidence: the confidence a frame must exceed; "
                         "phat_or_<timing>: the PHAT peak ratio above which PHAT is taken"),
    "--agree-lags": ("agree_lags", int,
                     "agree_phat_<timing>: PHAT is taken where its peak lag is within this many "
                     "lags of the timing's (default 1)"),
    "--switch-confidence": ("switch_confidence", str,
                            "phat_or_<timing>, agree_phat_<timing>: the confidence they report "
                            "(what --confidence-timing own reads): chosen (the peak ratio of the "
                            "correlation taken, default) or base (the timing's own on every frame)"),
    "--disagree-confidence": ("disagree_confidence", float,
                              "agree_phat_<timing>: where PHAT and the timing disagree the "
                              "confidence r becomes 1 + S (r - 1), S in (0, 1] (default 1: as it "
                              "is), so a gate asks more of a frame only the timing supports"),
    "--min-speech-probability": ("min_speech_probability", float,
                                 "srmr+silero, srmr+confidence+silero: the silero-vad speech "
                                 "probability a frame must exceed (default 0.5)"),
    "--confidence-timing": ("confidence_timing", str,
                            "correlation the confidence selector reads: xcorr, cc, phat, scot, "
                            "or own (the --timing method's own, the track's confidence)"),
    "--noise-tc": ("noise_tc_s", float, "noise-aware timings: time constant of the noise "
                   "estimate in seconds of noise frames"),
    "--noise-window": ("noise_window_s", float, "noise-aware timings: minimum-statistics "
                       "window in seconds"),
    "--noise-margin": ("noise_margin", float, "noise-aware timings: a frame is noise up to "
                       "this factor above the window's lowest power"),
    "--snr-floor": ("snr_floor", float, "snr_weighted_phat: the lowest gain of a bin"),
    "--snr-oversubtraction": ("snr_oversubtraction", float,
                              "snr_weighted_phat: beta of max(1 - beta / SNR, floor)"),
    "--whiten-loading": ("whiten_loading", float, "whitened_gcc: diagonal loading, a "
                         "fraction of the frame's power"),
    "--weighting-model": ("weighting_model", str, "learned_phat: band-weighting network file "
                          "(default: packaged; torchdoa train-weighting makes one)"),
    "--band-floor": ("band_floor", float, "learned_phat: the least weight of a band, "
                     "floor + (1 - floor) * the network's (0: the network; 1: PHAT)"),
    "--band-floor-snr": ("band_floor_snr", float, "learned_phat: beta > 0 scales each band's "
                         "floor by max(1 - beta N / P, 0) against the noise estimate, so a band "
                         "a steady noise explains gets none (default 0: the floor alike)"),
    "--integrate-tc": ("integrate_tc_s", float, "<timing>+integrated: time constant of "
                       "the sum over frames in seconds"),
    "--track-hold": ("track_hold_s", float, "--track: seconds a track is held without a measurement"),
    "--track-walk": ("track_walk_deg_s", float, "--track: random walk of the talker, deg per sqrt(s)"),
    "--track-meas-std": ("track_meas_std_deg", float, "--track: spread of one measurement, deg"),
    "--track-gate": ("track_gate", float, "--track: a measurement joins the track when the track "
                     "predicts it this many times better than chance"),
    "--track-birth": ("track_birth_count", int, "--track: agreeing measurements that start a track"),
    "--track-min-weight": ("track_min_weight", float, "--track: the least weight (1 - 1 / "
                           "confidence) of a measurement that may start a track"),
    "--track-birth-window": ("track_birth_window_s", float, "--track: seconds within which the "
                             "agreeing measurements must fall"),
    "--track-birth-gate": ("track_birth_gate_deg", float, "--track: degrees within which they agree"),
    "--track-max-speed": ("track_max_speed_deg_s", float, "--track: fastest talker of the "
                          "constant-velocity model, deg/s (0: a random walk alone)"),
    "--track-speed-tc": ("track_speed_tc_s", float, "--track: seconds a talker keeps its speed"),
    "--track-ego-suppress": ("track_ego_suppress", float, "--track: in [0, 1], how much a "
                             "measurement where the rejected frames point (the robot's own "
                             "noise, fixed to the head) loses of its weight (0: off)"),
    "--track-ego-tc": ("track_ego_tc_s", float, "--track: seconds the ego-noise map remembers"),
    "--track-weight-power": ("track_weight_power", float, "--track: a measurement weighs 1 - "
                             "confidence^-P (default 1; more for a timing whose peak ratios sit "
                             "near 1, e.g. learned_phat)"),
    "--track-pause-birth": ("track_pause_birth_s", float, "--track: where > 0, a candidate "
                            "after this many seconds without a measurement starts a track alone "
                            "(a new turn's first frame; default 0: off)"),
    "--track-confirm": ("track_confirm_s", float, "--track: a track followed for less than this "
                        "many seconds is young and held only --track-young-hold after its last "
                        "measurement (a foley burst that passes the selection; default 0: off)"),
    "--track-young-hold": ("track_young_hold_s", float, "--track: seconds a young track (see "
                           "--track-confirm) is held, at most --track-hold (default 1)"),
    "--track-coast": ("track_coast_s", float, "--track: where > 0, seconds after its last "
                      "measurement that a track keeps moving at the talker's speed (--track-max-speed), "
                      "then holds its place through the pause (default 0: no limit)"),
    "--track-young-yield": ("track_young_yield", float, "--track: where > 0, a young track (see "
                            "--track-confirm) yields to a confident frame elsewhere, which starts "
                            "a track alone (default 0: off)"),
    "--track-revive": ("track_revive_s", float, "--track: where > 0, a dropped track (a young one "
                       "after --track-young-hold) revives with its id and age on a frame it expects "
                       "within this many seconds of its last (default 0: off)"),
    "--track-still-walk": ("track_still_walk_deg_s", float, "--track: where > 0, the belief keeps a "
                           "still mode whose random walk is this (deg per sqrt(s)) beside the moving "
                           "ones of --track-walk, so a talker standing still keeps the side a head "
                           "turn told (default 0: off)"),
    "--track-support": ("track_support_s", float, "--track: where > 0, a frame the selection "
                        "rejected that the track expects holds it, its belief unmoved, up to this "
                        "many seconds after its last measurement (a talker whose frames pass "
                        "sparsely, as under motor noise; default 0: off)"),
    "--track-axis-reflect": ("track_axis_reflect", float, "--track: in [0, 1], the share of the "
                             "belief the motion model would carry across the interaural axis that "
                             "it keeps on its side (the front/back odds a head turn told last until "
                             "the next turn; default 0: off)"),
    "--track-side-walk": ("track_side_walk_deg_s", float, "--track: deg/sqrt(s); where > 0, a side "
                          "filter chooses the track's side: a talker belief never reset between "
                          "tracks beside one of sources fixed to the head, this their random walk "
                          "(default 0: off)"),
    "--track-side-own": ("track_side_own", float, "--track: in [0, 1], how much of the track's own "
                         "front/back odds the side filter's are multiplied by (0, the default: the "
                         "side filter's alone; 1: both as evidence)"),
    "--track-keep-side": ("track_keep_side", float, "--track: in [0, 1), the share of a new "
                          "track's prior that keeps the old track's front/back odds (a talker "
                          "who moves between turns keeps the side a head turn told apart)"),
    "--stream-stages": ("stream_stages", int, "the live stream: chunks a frame's work is spread "
                        "over (1: all in the chunk that completes it; 2: its selection one chunk "
                        "later; 3: the tracker one more), each delaying the rows by a chunk"),
    "--track-memory": ("track_memory", float, "--track: in [0, 1), the share of a new track's "
                       "prior taken from the belief before it (keeps a head turn's front-back)"),
}


def param_parser() -> argparse.ArgumentParser:
    """``--config`` and the parameter flags of every command that runs the pipeline."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("pipeline parameters (override --config)")
    g.add_argument("--config", type=Path, help="parameter TOML, e.g. configs/paper_best.toml")
    for flag, (dest, typ, help_) in PARAM_FLAGS.items():
        g.add_argument(flag, dest=dest, type=typ, help=help_)
    return p


def dataset_parser() -> argparse.ArgumentParser:
    """The arguments of every command that reads a dataset."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("dataset", type=Path, nargs="?", help="dataset folder (default: the example)")
    p.add_argument("--split", default="train", choices=["train", "test", "all"])
    p.add_argument("--resample", type=int, help="resample the dataset to this rate")
    return p


def json_parser() -> argparse.ArgumentParser:
    """``--json`` of every command that prints results."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--json", action="store_true", help="one JSON object on standard output")
    return p


def progress_parser() -> argparse.ArgumentParser:
    """``--no-progress`` of the long-running commands."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--no-progress", action="store_true", help="no progress bars or messages")
    return p


def resolve_params(args, dataset: Optional[Dataset] = None) -> Params:
    """``--config`` file, then the parameter flags; D falls back to the dataset's nominal."""
    data = {}
    if args.config is not None:
        table = params_table(args.config)
        params_from_table(table, args.config)  # the file alone is valid
        data = dict(table)
    for dest, _, _ in PARAM_FLAGS.values():
        v = getattr(args, dest, None)
        if v is not None:
            data[dest] = v
    if "ear_distance_m" not in data and dataset is not None and dataset.ear_distance_m:
        data["ear_distance_m"] = dataset.ear_distance_m
    return Params.from_dict(data)


def ear_distance_from_dataset(args, dataset: Optional[Dataset]) -> bool:
    """Whether :func:`resolve_params` took the ear distance from ``dataset`` (neither the
    ``--config`` file nor ``--ear-distance`` gives one): a config written from such a run
    leaves it out, so that it stays the head's wherever the file is used."""
    if getattr(args, "ear_distance_m", None) is not None or dataset is None or not dataset.ear_distance_m:
        return False
    return args.config is None or "ear_distance_m" not in params_table(args.config)


def ear_distance_note(ear_distance_m: float) -> str:
    """The written config's line for an ear distance left out (:func:`ear_distance_from_dataset`)."""
    return (f"The ear distance is left out: it is the head's (this run used the dataset's, "
            f"{ear_distance_m:g} m; --ear-distance, `torchdoa calibrate --write-config`).")


def load_dataset_arg(args) -> Dataset:
    """The dataset a command names (``dataset``, ``--resample``), or the example."""
    path = args.dataset
    if path is None:
        path = example_path()
        print(f"no dataset given: using the example dataset at {path}", file=sys.stderr)
    return load_dataset(path, resample_to=args.resample)


def extra_recordings(paths, ds: Dataset, flag: str, sources: Optional[list] = None) -> list:
    """Every recording of the datasets ``paths`` names (``flag``'s values, e.g. scenes of
    ``torchdoa simulate``), at ``ds``'s sample rate. Where ``sources`` is a list, each
    recording's ``path/id`` is appended to it: simulated sets share their ids."""
    recs = []
    for path in paths or []:
        extra = load_dataset(path, resample_to=ds.sample_rate)
        recs.extend(extra.recordings)
        if sources is not None:
            sources.extend(f"{path}/{r.id}" for r in extra.recordings)
    if recs and not any(len(r.labels) for r in recs):
        raise ValueError(f"{flag}: the datasets have no labelled speech")
    return recs


def number_list(text: str, flag: str) -> list:
    """The numbers of a comma-separated flag such as ``--frames 0.35,0.45``."""
    try:
        values = [float(f) for f in text.split(",") if f.strip()]
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated numbers, got {text!r}") from None
    if not values:
        raise ValueError(f"{flag} is empty")
    return values


def add_command(sub, name: str, example: str, parents, help: str) -> argparse.ArgumentParser:
    """A subcommand with the shared ``parents`` arguments, ending its help with ``example``."""
    return sub.add_parser(name, parents=parents, help=help, epilog=f"example:  {example}",
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def say(args):
    """A progress printer to standard error, or None under ``--no-progress``."""
    return None if getattr(args, "no_progress", False) else (lambda m: print(m, file=sys.stderr))


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("torchdoa")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    """The ``torchdoa`` parser: each command module adds its subcommand."""
    from . import COMMANDS

    parents = {"params": param_parser(), "dataset": dataset_parser(), "json": json_parser(),
               "progress": progress_parser()}
    parser = argparse.ArgumentParser(prog="torchdoa", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"torchdoa {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        p = add_command(sub, command.NAME, command.EXAMPLE,
                        [parents[k] for k in command.PARENTS], command.HELP)
        command.add_arguments(p)
        p.set_defaults(func=command.run)
    return parser


def main(argv=None) -> int:
    """Run one command; a bad dataset or parameter is one line on standard error, exit 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    import torch

    # Denormal floats (near-silent frames) slow the FFT work several-fold; flushing
    # them to zero changes nothing measurable, and every command does the same.
    torch.set_flush_denormal(True)
    try:
        return args.func(args)
    except (DatasetError, ValueError) as exc:
        print(f"torchdoa {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`| head`): end quietly, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
