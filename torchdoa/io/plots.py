"""Figures: a track like the paper's Fig. 14 to 16 (more figures in ``search``)."""
import math
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch

from .dataset import Labels


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Union[str, Path], dpi: int = 100) -> Path:
    """Lay out, write (creating the folder) and close a figure."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fig.get_layout_engine() is None:  # constrained figures lay themselves out
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _frame_step_figure(plt, contour, label: str, title: str):
    """A contour over step (x) and frame size (y), as the paper's Fig. 7 and 9 to 12;
    ``contour(ax)`` draws it and returns the mappable."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    fig.colorbar(contour(ax), ax=ax, label=label)
    ax.set_xlabel("step size (fraction of frame)")
    ax.set_ylabel("frame size (s)")
    ax.set_title(title)
    return fig


def plot_track(track, path: Union[str, Path], labels: Optional[Labels] = None,
               title: str = "", talker=None, yaw_deg=None) -> Path:
    """Write :func:`track_figure` to ``path`` (PNG)."""
    return _save(track_figure(track, labels, title, talker, yaw_deg), path, 110)


def track_figure(track, labels: Optional[Labels] = None, title: str = "", talker=None, yaw_deg=None):
    """Estimated azimuth over time: good frames as dots, the other frames faint,
    labelled speech periods shaded, the ground truth as a dotted line; with ``talker``
    (the tracker's ``(frames, 6)`` columns) its track and +-2 std band too, over the
    full circle, and a panel below with its front probability ``p_front`` (where the
    labels say, dots at 1 for a talker in front and 0 behind, so a confusion is a line
    far from its dots) and, with ``yaw_deg (frames,)``, the head's yaw: front and back
    are told apart by the turns, so the panel shows when and how far. A matplotlib
    figure."""
    plt = _pyplot()
    if talker is not None and len(talker):
        fig, (ax, low) = plt.subplots(2, 1, figsize=(10, 5.0), sharex=True,
                                      gridspec_kw={"height_ratios": [3, 1.2]})
    else:
        fig, ax = plt.subplots(figsize=(10, 3.6))
        low = None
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
    full = talker is not None or (labels is not None and len(labels)
                                  and float(labels.azimuth_start_deg.abs().max()) > 90)
    if low is not None:
        tc = talker.double().numpy()
        # break the line where the track wraps around +-180 or is inactive
        a = tc[:, 0].copy()
        a[1:][abs(a[1:] - a[:-1]) > 180] = float("nan")
        ax.plot(t, a, "-", color="tab:red", lw=1.6, label="talker track")
        ax.fill_between(t, tc[:, 0] - 2 * tc[:, 1], tc[:, 0] + 2 * tc[:, 1], color="tab:red", alpha=0.15,
                        lw=0, label="track +-2 std")
        p_front = np.where(tc[:, 4] > 0, tc[:, 3], np.nan)  # none while no track is active
        low.plot(t, p_front, "-", color="tab:red", lw=1.4, label="p_front (track)")
        low.axhline(0.5, color="0.5", lw=0.8, ls="--")
        if labels is not None and len(labels):
            speech, truth = labels.frames(track.times.double())
            sp = speech.numpy().astype(bool)
            front = (truth.abs() < math.pi / 2).double().numpy()
            low.plot(t[sp], front[sp], ".", color="k", ms=2.5, label="talker in front (labels)")
        low.set_ylim(-0.05, 1.05)
        low.set_ylabel("p_front")
        low.grid(alpha=0.3)
        if yaw_deg is not None:
            yaw_ax = low.twinx()
            yaw_ax.plot(t, np.asarray(yaw_deg, dtype=float), "-", color="tab:purple", lw=1.0,
                        label="head yaw")
            yaw_ax.set_ylabel("yaw (deg)", color="tab:purple")
            yaw_ax.legend(loc="lower right", fontsize=7)
        low.legend(loc="upper right", fontsize=7, ncol=2)
        low.set_xlabel("time (s)")
    else:
        ax.set_xlabel("time (s)")
    ax.set_ylabel("azimuth (deg, + = left)")
    ax.set_ylim(*((-185, 185) if full else (-95, 95)))
    ax.set_xlim(0, max(float(t[-1]) if len(t) else 1.0, 1.0))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=4)
    if title:
        ax.set_title(title)
    return fig


def plot_grid(res, folder: Union[str, Path], objective: str = "joint_reg") -> list:
    """Figures like the paper's Fig. 7, 8, 11-13 from a grid search."""
    plt = _pyplot()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    import numpy as np

    frames = np.array(res.frames)
    steps = np.array(res.steps)
    for name in ("doa", "classification", "joint", "joint_reg"):
        best = res.best[name].amin(dim=(0, 1)).numpy()  # (F, S), best over methods and pairs
        best = np.where(np.isfinite(best), best, np.nan)
        fig = _frame_step_figure(
            plt, lambda ax, best=best: ax.contourf(steps, frames, best, levels=20, cmap="viridis"),
            name, f"grid: best {name} over methods and thresholds")
        paths.append(_save(fig, folder / f"grid_{name}_frame_step.png"))
    mean = res.mean_finite[objective].numpy()
    fig, ax = plt.subplots(figsize=(6, 4))
    per_frame = mean.reshape(-1, len(frames), len(steps)).transpose(1, 0, 2).reshape(len(frames), -1)
    finite = np.isfinite(per_frame)
    # A frame size where no configuration has a finite value (a floor none passes) is a gap.
    means = np.where(finite.any(1), np.where(finite, per_frame, 0.0).sum(1)
                     / np.maximum(finite.sum(1), 1), np.nan)
    ax.plot(frames, means, "o-")
    ax.set_xlabel("frame size (s)")
    ax.set_ylabel(f"mean {objective} (finite trials)")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, folder / f"grid_frame_mean_{objective}.png"))
    if res.held_out is not None:
        paths.append(_plot_held_out_gap(plt, res, objective, folder / f"grid_{objective}_"
                                        "in_sample_vs_held_out.png"))
    return paths


def _plot_held_out_gap(plt, res, objective: str, path: Path) -> Path:
    """The frame-step plane's best ``objective`` over methods, in-sample beside
    cross-validated (one colour scale): the gap is what the search flatters."""
    import numpy as np

    ins = res.best[objective].amin(dim=(0, 1)).numpy()
    held = res.held_out[objective].amin(dim=(0, 1)).numpy()
    ins, held = (np.where(np.isfinite(a), a, np.nan) for a in (ins, held))
    both = np.concatenate([ins[np.isfinite(ins)], held[np.isfinite(held)]])
    levels = np.linspace(both.min(), both.max(), 21) if both.size and both.max() > both.min() \
        else 20
    # constrained layout: one colour bar shared by both panels
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True, layout="constrained")
    for ax, arr, title in ((axes[0], ins, "in-sample"), (axes[1], held, "held out")):
        cs = ax.contourf(res.steps, res.frames, arr, levels=levels, cmap="viridis")
        ax.set_xlabel("step size (fraction of frame)")
        ax.set_title(f"{title} {objective}")
    axes[0].set_ylabel("frame size (s)")
    fig.colorbar(cs, ax=axes, label=objective)
    if res.held_out_se is not None and bool(torch.isfinite(res.held_out[objective]).any()):
        # Where the cross-validated choice could fall: the configurations the recordings
        # cannot tell from the best (one standard error), the best, and the one chosen.
        near = res.within_one_se(objective)
        axes[1].scatter([res.steps[c[3]] for c in near], [res.frames[c[2]] for c in near], s=22,
                        facecolors="none", edgecolors="white",
                        label=f"within one standard error of the best ({len(near)})")
        best = res.best_held_out_index(objective)
        axes[1].scatter([res.steps[best[3]]], [res.frames[best[2]]], marker="x", c="red", s=50,
                        label="best held-out value")
        if res.one_se:
            chosen = res.best_index(objective, held_out=True)
            axes[1].scatter([res.steps[chosen[3]]], [res.frames[chosen[2]]], marker="*", c="orange",
                            s=120, label="chosen (one-standard-error rule)")
        axes[1].legend(loc="upper right", fontsize=7)
    return _save(fig, path)


def plot_trials(trials, folder: Union[str, Path], objective: str) -> list:
    """TPE trials over frame and step size (the paper's Fig. 9-12) and frame vs objective."""
    plt = _pyplot()
    import numpy as np

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pts = [(t.params["frame_s"], t.params["step"], t.value) for t in trials
           if t.value is not None and np.isfinite(t.value)]
    paths = []
    if len(pts) < 3:
        return paths
    f, s, v = (np.array(x) for x in zip(*pts, strict=True))

    def contour(ax):
        ax.plot(s, f, "k.", ms=2)
        return ax.tricontourf(s, f, v, levels=20, cmap="viridis")

    fig = _frame_step_figure(plt, contour, objective,
                             f"TPE: {objective} over {len(pts)} finite trials")
    paths.append(_save(fig, folder / f"tpe_{objective}_frame_step.png"))
    return paths


def plot_latency(rows, path: Union[str, Path], paper=((0.35, 0.363),)) -> Path:
    """Onset-to-DOA latency over frame size (mean +- std), like the paper's Fig. 18."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.6))
    f = [r.frame_s for r in rows]
    ax.errorbar(f, [r.mean_s for r in rows], yerr=[r.std_s for r in rows], fmt="o-",
                capsize=4, label="torchdoa (streamed, 10 ms chunks)")
    ax.plot([p[0] for p in paper], [p[1] for p in paper], "s", color="tab:red",
            label="paper, REEM-C (0.35 s frames)")
    ax.plot(f, f, ":", color="0.5", label="one frame length")
    ax.set_xlabel("frame size (s)")
    ax.set_ylabel("onset to DOA (s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path, 120)


def plot_compare(rows, path: Union[str, Path]) -> Path:
    """F1, MSE and mean onset-to-DOA latency over frame size, one line per selector
    (:func:`torchdoa.compare.compare_selectors`), the reference row as a dashed line."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    panels = (("f1", "F1 (held out)"), ("mse", "MSE (rad$^2$, held out)"),
              ("latency_mean_s", "onset-to-DOA latency (s)"))
    selectors = [s for s in dict.fromkeys(r.selector for r in rows) if s != "paper"]
    for ax, (key, label) in zip(axes, panels, strict=True):
        for sel in selectors:
            mine = sorted((r for r in rows if r.selector == sel), key=lambda r: r.frame_s)
            ax.plot([r.frame_s for r in mine], [getattr(r, key) for r in mine], "o-", label=sel)
        for r in rows:
            if r.selector == "paper":
                ax.axhline(getattr(r, key), color="k", ls="--", lw=1,
                           label=f"paper config ({r.frame_s:.2f} s)")
        if key == "latency_mean_s":
            ax.axhline(0.25, color="r", ls=":", lw=1, label="0.25 s")
        ax.set_xlabel("frame size (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def plot_mae_differences(series: dict, baseline: str, path: Union[str, Path],
                         scored: str = "held out") -> Path:
    """Each recording's MAE minus the baseline's, with its 95 % paired-bootstrap
    interval, one marker per labelled series ``{label: {recording: [difference, low,
    high]}}`` (``mae_difference_by_recording`` of
    :func:`torchdoa.experiments.compare.compare_weightings` or of ``evaluate
    --baseline``): left of 0 the series is better there, right of it worse; an interval
    across 0 is what the recording's turns cannot tell apart. ``scored`` says how the
    MAEs were scored (the axis label)."""
    plt = _pyplot()
    if not series:
        raise ValueError(f"no MAE differences against {baseline} to draw")
    recordings = list(next(iter(series.values())))
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(recordings) * len(series) + 1.5))
    offsets = torch.linspace(-0.25, 0.25, len(series)).tolist() if len(series) > 1 else [0.0]
    for (label, differences), dy in zip(series.items(), offsets, strict=True):
        y, x, lo, hi = [], [], [], []
        for i, rec in enumerate(recordings):
            diff, low, high = differences[rec]
            if diff != diff:
                continue  # a recording where either kept no frame
            y.append(i + dy)
            x.append(diff)
            lo.append(diff - low if low == low else 0.0)
            hi.append(high - diff if high == high else 0.0)
        ax.errorbar(x, y, xerr=[lo, hi], fmt="o", capsize=3, label=label)
    ax.axvline(0.0, color="k", lw=1)
    ax.set_yticks(range(len(recordings)), recordings)
    ax.invert_yaxis()
    ax.set_xlabel(f"MAE minus {baseline}'s (deg, {scored})\n95 % interval over talker turns")
    ax.grid(alpha=0.3, axis="x")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_confidence(report, path: Union[str, Path], title: str = "") -> Path:
    """Held-out error per confidence decile, and the error of the frames a confidence
    gate keeps against the fraction kept
    (:func:`torchdoa.experiments.confidence.confidence_report`)."""
    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    x = list(range(1, len(report.deciles) + 1))
    for key, style in (("mae_deg", "o-"), ("rmse_deg", "s-"), ("median_deg", "^-")):
        ax1.plot(x, [getattr(r, key) for r in report.deciles], style, label=key[:-4].upper())
    ax1.set_xlabel("confidence decile (cut on the other recordings)")
    ax1.set_ylabel("held-out error (deg)")
    ax1.set_xticks(x)
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    kept = [r.kept for r in report.gates]
    ax2.plot(kept, [r.rmse_deg for r in report.gates], "s-", label="RMSE")
    ax2.plot(kept, [r.mae_deg for r in report.gates], "o-", label="MAE")
    ax2.set_xlabel("fraction of speech frames kept (highest confidence)")
    ax2.set_ylabel("held-out error (deg)")
    ax2.invert_xaxis()
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, path, 120)


def plot_track_candidates(points, best: int, held_out, path: Union[str, Path]) -> Path:
    """The tracker search's candidates: sigma-weighted coverage against false-track
    share, in-sample (``points``: one dict per candidate, the ``--config``'s first), the
    ``best`` marked, and ``held_out`` (the procedure's held-out dict, or None)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.scatter([p["false_track_frac"] for p in points], [p["coverage"] for p in points], s=8, c="0.6",
               label="candidates (in-sample)")
    b, c = points[0], points[best]
    ax.scatter([b["false_track_frac"]], [b["coverage"]], marker="s", c="k", label="--config")
    ax.scatter([c["false_track_frac"]], [c["coverage"]], marker="*", s=120, c="tab:red",
               label="chosen (in-sample)")
    if held_out is not None:
        ax.scatter([held_out["false_track_frac"]], [held_out["coverage"]], marker="D", c="tab:blue",
                   label="held out (each fold's choice)")
    ax.set_xlabel("false-track share of non-speech time")
    ax.set_ylabel("coverage (track within 10 deg)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_band_weights(frequency_hz, weights: dict, path: Union[str, Path], title: str = "") -> Path:
    """learned_phat's mean band weight over each recording's speech frames against
    frequency: ``frequency_hz`` ``(B,)``, ``weights`` ``{label: (B,)}``
    (``torchdoa train-weighting --plot``)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for label, w in weights.items():
        ax.plot(frequency_hz, w, lw=1.2, label=label)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("mean weight over speech frames")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(title or "learned_phat: band weights (1 = plain PHAT)")
    return _save(fig, path, 120)
