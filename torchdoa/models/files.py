"""The files of the learned models (the band weighting of ``learned_phat``, the
``learned`` frame selector): a ``.pt`` state dict with the architecture, the features
the model reads, the sample rate of the audio it was trained on, and ``meta`` (how it
was trained).

The sample rate is part of what a model means: the band weighting's bands and its
``frequency`` feature are fractions of the Nyquist band, and the selector reads PHAT's
peak over bins that span it. At another rate the same network runs without error and
weighs other frequencies, so a model refuses audio of another rate (:func:`check_sample_rate`).
Files written before the rate was recorded load with a rate of 0 (unknown) and are not
checked.
"""
import json
from pathlib import Path
from typing import Optional, Sequence, Union

import torch


def save_model_file(path: Union[str, Path], state_dict: dict, features: Sequence[str],
                    sample_rate: int, meta: Optional[dict] = None, **architecture) -> None:
    """Write a model file: ``state_dict``, the ``features`` it reads, the ``sample_rate``
    (Hz, 0: unknown) of its training audio, ``meta`` and the ``architecture`` arguments."""
    torch.save({"state_dict": state_dict, **architecture, "features": list(features),
                "sample_rate": int(sample_rate), "meta": meta or {}}, path)


def load_model_file(path: Union[str, Path], kind: str, features: Sequence[str]) -> dict:
    """The contents of a file :func:`save_model_file` wrote, with ``sample_rate`` 0 where
    an older file has none; a clear error where the file is missing or its model reads
    other ``features`` than this version computes. ``kind`` names the model in errors."""
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise ValueError(f"{path}: {kind} model not found") from exc
    if list(data.get("features", [])) != list(features):
        raise ValueError(f"{path}: {kind} trained on features {data.get('features')}, "
                         f"this version computes {list(features)}")
    data.setdefault("sample_rate", 0)
    return data


def model_meta(path: Union[str, Path]) -> dict:
    """The ``meta`` of a model file, as plain JSON types."""
    return json.loads(json.dumps(torch.load(path, map_location="cpu", weights_only=True)["meta"]))


def check_sample_rate(kind: str, trained_rate: int, sample_rate: int, retrain: str) -> None:
    """Refuse audio at ``sample_rate`` for a model trained at ``trained_rate`` (0: unknown,
    not checked). ``retrain``: the command that trains one (``train-weighting``)."""
    if trained_rate and int(trained_rate) != int(sample_rate):
        raise ValueError(f"the {kind} model was trained on {trained_rate} Hz audio and this "
                         f"audio is {sample_rate} Hz, where its features would mean other "
                         f"frequencies: resample the audio (--resample {trained_rate}) or "
                         f"train a model on {sample_rate} Hz recordings (torchdoa {retrain})")
