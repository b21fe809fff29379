"""Report formats: JSON numbers, the track CSV, markdown tables."""
import math
from pathlib import Path
from typing import Dict, Sequence, Union

import numpy as np

from .columns import TRACK_HEADER


def json_number(v):
    """A float for JSON: infinities and NaN as the strings ``"inf"``, ``"-inf"``, ``"nan"``."""
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v

def jsonable(value):
    """``value`` (a dict, list or tuple, nested to any depth) with every float made
    JSON-safe by :func:`json_number`."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return json_number(value)


def load_track_csv(path: Union[str, Path]) -> Dict[str, np.ndarray]:
    """Read a track CSV written by :meth:`torchdoa.core.pipeline.Track.write_csv`."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    # Tracks of earlier releases have no confidence column.
    return {k: np.atleast_1d(data[k]) for k in TRACK_HEADER if k in data.dtype.names}


def markdown_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A markdown table of ``rows`` (cells already formatted as text)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
