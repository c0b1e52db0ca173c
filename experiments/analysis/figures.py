"""Matplotlib figures of the two sweeps (paper Figures 12-18), drawn with the Agg backend.

Every function takes the seed-averaged tables of `experiments.analysis.report` (dicts with the
metric, `<metric>_low` and `<metric>_high` keys), draws one small figure and writes it atomically
as a PNG to `path`. Imported lazily by report.py, so the tables work without matplotlib.
"""

from __future__ import annotations

import io
import pathlib
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from freshnet_jax.geometry import pitch_yaw_from_axis  # noqa: E402
from gsplat_jax.io import atomic  # noqa: E402

DPI = 80
KIND_COLORS = {"original": "tab:blue", "rendered": "tab:orange", "mixed": "tab:green"}


def _save(fig, path) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    plt.close(fig)
    atomic.write_bytes(path, buf.getvalue())
    return path


def _yerr(rows: Sequence[Mapping], metric: str) -> np.ndarray | None:
    """[2, N] distances from the value to the interval bounds, or None without intervals."""
    if not rows or f"{metric}_low" not in rows[0]:
        return None
    v = np.array([r[metric] for r in rows])
    lo = np.array([r[f"{metric}_low"] for r in rows])
    hi = np.array([r[f"{metric}_high"] for r in rows])
    return np.maximum(np.stack([v - lo, hi - v]), 0.0)


def detection_vs_test_limit(table: Sequence[Mapping], source: str, path) -> pathlib.Path:
    """Figures 12-13: F1 and neutral F1 against the test occlusion limit [%], one line per train
    limit, bars = 95% bootstrap intervals. table: occlusion_sweep.csv rows of this source."""
    rows = [r for r in table if r["source"] == source]
    trains = sorted({r["train_limit"] for r in rows}, reverse=True)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3), sharex=True, layout="constrained")
    for ax, metric, title in zip(axes, ("f1", "neutral_f1"), ("F1", "Neutral F1"), strict=True):
        for tr in trains:
            line = sorted(
                (r for r in rows if r["train_limit"] == tr), key=lambda r: r["test_limit"]
            )
            x = [100 * r["test_limit"] for r in line]
            y = [r[metric] for r in line]
            ax.errorbar(
                x,
                y,
                yerr=_yerr(line, metric),
                marker=".",
                capsize=2,
                label=f"train <= {100 * tr:.4g}%",
            )
        ax.set(xlabel="test occlusion limit [%]", ylabel=title, title=f"{title}, {source} images")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    return _save(fig, path)


def occlusion_bins(bins: Mapping, title: str, path) -> pathlib.Path:
    """Figures 14-15: recall, position error [mm] and angle error [deg] per occlusion bin.
    bins: edges [B+1] (fractions) and recall / position_error_mm / angle_error_deg [B], with
    optional `<metric>_low` / `<metric>_high` [B]."""
    edges = 100 * np.asarray(bins["edges"])
    centers = 0.5 * (edges[1:] + edges[:-1])
    labels = [f"{a:.0f}-{b:.0f}" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    fig, axes = plt.subplots(1, 3, figsize=(10, 3), layout="constrained")
    names = (
        ("recall", "Recall"),
        ("position_error_mm", "Position error [mm]"),
        ("angle_error_deg", "Angle error [deg]"),
    )
    for ax, (metric, ylabel) in zip(axes, names, strict=True):
        y = np.asarray(bins[metric], np.float64)
        yerr = None
        if f"{metric}_low" in bins:
            yerr = np.maximum(np.stack([y - bins[f"{metric}_low"], bins[f"{metric}_high"] - y]), 0)
        ax.errorbar(centers, y, yerr=yerr, marker="o", capsize=2, linestyle="-")
        ax.set_xticks(centers, labels, rotation=45, fontsize=7)
        ax.set(xlabel="fruit occlusion [%]", ylabel=ylabel)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def _per_kind(table: Sequence[Mapping]):
    kinds = [k for k in KIND_COLORS if any(r["kind"] == k for r in table)]
    for k in kinds:
        yield k, sorted((r for r in table if r["kind"] == k), key=lambda r: r["fraction"])


def _label_count_axis(ax, ylabel: str) -> None:
    ax.set_xscale("log", base=2)
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.set(xlabel="normalised label count", ylabel=ylabel)
    ax.grid(alpha=0.3)


def detection_vs_label_count(table: Sequence[Mapping], path) -> pathlib.Path:
    """Figure 16: F1 and neutral F1 against the normalised label count, one line per kind.
    table: dataset_size.csv rows."""
    fig, axes = plt.subplots(1, 2, figsize=(8, 3), layout="constrained")
    for ax, metric, title in zip(axes, ("f1", "neutral_f1"), ("F1", "Neutral F1"), strict=True):
        for kind, rows in _per_kind(table):
            x = [r["fraction"] for r in rows]
            ax.errorbar(
                x,
                [r[metric] for r in rows],
                yerr=_yerr(rows, metric),
                marker="o",
                capsize=2,
                color=KIND_COLORS[kind],
                label=kind,
            )
        _label_count_axis(ax, title)
    axes[1].legend(fontsize=7)
    return _save(fig, path)


def pose_vs_label_count(table: Sequence[Mapping], path) -> pathlib.Path:
    """Figure 17: position error and angle error against the normalised label count; beside
    every angle error, the zero-orientation (x) and constant-axis (+) baselines on the same
    test fruits, shifted slightly left and right."""
    fig, axes = plt.subplots(1, 2, figsize=(8, 3), layout="constrained")
    for kind, rows in _per_kind(table):
        x = np.array([r["fraction"] for r in rows])
        c = KIND_COLORS[kind]
        axes[0].errorbar(
            x,
            [r["position_error_mm"] for r in rows],
            marker="o",
            capsize=2,
            yerr=_yerr(rows, "position_error_mm"),
            color=c,
            label=kind,
        )
        axes[1].errorbar(
            x,
            [r["angle_error_deg"] for r in rows],
            marker="o",
            capsize=2,
            yerr=_yerr(rows, "angle_error_deg"),
            color=c,
            label=kind,
        )
        for metric, shift, marker in (
            ("zero_axis_angle_error_deg", 0.92, "x"),
            ("constant_axis_angle_error_deg", 1.08, "+"),
        ):
            axes[1].errorbar(
                x * shift,
                [r[metric] for r in rows],
                yerr=_yerr(rows, metric),
                marker=marker,
                linestyle="none",
                capsize=1,
                color=c,
                alpha=0.6,
            )
    axes[1].plot([], [], "kx", label="zero-orientation baseline")
    axes[1].plot([], [], "k+", label="constant-axis baseline")
    _label_count_axis(axes[0], "position error [mm]")
    _label_count_axis(axes[1], "angle error [deg]")
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=6)
    return _save(fig, path)


def orientation_histograms(axes_by_fraction: Mapping, title: str, path) -> pathlib.Path:
    """Figure 18: pitch and yaw [deg] of the predicted (filled) and true (outline) axes of the
    matched test fruits, one column per normalised label count.
    axes_by_fraction: fraction -> (predicted [M, 3], true [M, 3])."""
    fractions = sorted(axes_by_fraction)
    fig, axes = plt.subplots(
        2, len(fractions), figsize=(2.4 * len(fractions), 4), squeeze=False, layout="constrained"
    )
    for j, f in enumerate(fractions):
        pred, true = axes_by_fraction[f]
        for i, (name, lim) in enumerate((("pitch", 90), ("yaw", 180))):
            ax = axes[i, j]
            bins = np.linspace(-lim, lim, 25)
            for a, kw in (
                (true, dict(fill=False, color="k", label="true")),
                (pred, dict(fill=True, alpha=0.6, color="tab:red", label="predicted")),
            ):
                angle = np.degrees(pitch_yaw_from_axis(np.asarray(a).reshape(-1, 3))[i])
                ax.stairs(np.histogram(angle, bins=bins)[0], bins, **kw)
            ax.set_xlabel(f"{name} [deg]", fontsize=7)
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(f"label count {f:g}", fontsize=8)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(title, fontsize=9)
    return _save(fig, path)
