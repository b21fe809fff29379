"""Figures: a track like the paper's Fig. 14 to 16 (more figures in ``search``)."""
from pathlib import Path
from typing import Optional, Union

import torch

from .dataset import Labels


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_track(track, path: Union[str, Path], labels: Optional[Labels] = None,
               title: str = "") -> Path:
    """Estimated azimuth over time: good frames as dots, the other frames faint,
    labelled speech periods shaded, the ground truth as a dotted line."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 3.6))
    t = track.times.double().numpy()
    az = torch.rad2deg(track.azimuth.double()).numpy()
    good = track.good.numpy().astype(bool)
    if labels is not None and len(labels):
        for i, (s, e, a0, a1) in enumerate(labels.rows()):
            ax.axvspan(s, e, color="tab:green", alpha=0.18, lw=0,
                       label="annotated speech" if i == 0 else None)
            ax.plot([s, e], [a0, a1], ":", color="k", lw=1.4,
                    label="ground truth" if i == 0 else None)
    ax.plot(t[~good], az[~good], ".", color="0.75", ms=3, label="rejected frames")
    ax.plot(t[good], az[good], "o", color="tab:blue", ms=4, label="good frames (DOA)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("azimuth (deg, + = left)")
    ax.set_ylim(-95, 95)
    ax.set_xlim(0, max(float(t[-1]) if len(t) else 1.0, 1.0))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=4)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
