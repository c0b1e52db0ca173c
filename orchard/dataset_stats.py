"""Statistics and figures of a dataset, per split.

What the paper shows of its two datasets (figures "Original data distribution" and "Rendered data
distribution"): the fruit orientations of each split as a pitch-yaw histogram, a 3D view of the
orientations, and the occlusion histogram; and (table "annotation effort") the number of manual
3D annotations against the labels they produced (105 annotations for 28,191 labels: the effort is
reduced by 1 - 105 / 28,191 = 99.6 %).

Angles are reported in degrees (the labels hold radians); pitch in [-90, 90], yaw in [-180, 180],
binned by 10 degrees; occlusion in [0, 1], binned by 0.05.
"""

from __future__ import annotations

import pathlib

import numpy as np

from gsplat_jax.io import atomic
from orchard.dataset import Dataset, read_dataset

PITCH_EDGES_DEG = np.linspace(-90.0, 90.0, 19)
YAW_EDGES_DEG = np.linspace(-180.0, 180.0, 37)
OCCLUSION_EDGES = np.linspace(0.0, 1.0, 21)
_MAX_3D_POINTS = 3000


def _collect(dataset: Dataset, split: str, max_occlusion) -> dict:
    """The labels of one split as flat arrays: pitch/yaw [N] degrees, occlusion [N], axis [N, 3],
    fruit keys [N] (tree, fruit_id), labels per image [images], sources [images]."""
    rows = dict(pitch=[], yaw=[], occlusion=[], axis=[], fruit=[], calyx_visible=[])
    per_image, sources = [], []
    for s in dataset.split(split):
        lab = dataset.labels(s, max_occlusion)
        per_image.append(len(lab))
        sources.append(s.source)
        rows["pitch"].append(np.degrees(lab.pitch))
        rows["yaw"].append(np.degrees(lab.yaw))
        rows["occlusion"].append(lab.occlusion)
        rows["axis"].append(np.reshape(lab.axis, (-1, 3)))
        rows["fruit"] += list(zip(lab.tree.tolist(), lab.fruit_id.tolist(), strict=True))
        rows["calyx_visible"].append(lab.calyx_visible)
    out = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in rows.items() if k != "fruit"}
    out["axis"] = out["axis"].reshape(-1, 3)
    out.update(fruit=rows["fruit"], per_image=np.asarray(per_image, int), sources=sources)
    return out


def _histogram(values: np.ndarray, edges: np.ndarray) -> dict:
    return dict(edges=edges.tolist(), counts=np.histogram(values, edges)[0].tolist())


def _split_statistics(c: dict, trees: list) -> dict:
    n = len(c["occlusion"])
    pitch_yaw = np.histogram2d(c["pitch"], c["yaw"], [PITCH_EDGES_DEG, YAW_EDGES_DEG])[0]
    return dict(
        images=len(c["per_image"]),
        images_with_labels=int(np.count_nonzero(c["per_image"])),
        labels=n,
        labels_per_image=dict(
            mean=float(c["per_image"].mean()) if len(c["per_image"]) else 0.0,
            max=int(c["per_image"].max(initial=0)),
        ),
        trees=list(trees),
        unique_fruits=len(set(c["fruit"])),
        sources={s: c["sources"].count(s) for s in sorted(set(c["sources"]))},
        calyx_visible=int(np.count_nonzero(c["calyx_visible"])),
        occlusion=dict(
            mean=float(np.mean(c["occlusion"])) if n else None,
            median=float(np.median(c["occlusion"])) if n else None,
            histogram=_histogram(c["occlusion"], OCCLUSION_EDGES),
        ),
        pitch_deg=_histogram(c["pitch"], PITCH_EDGES_DEG),
        yaw_deg=_histogram(c["yaw"], YAW_EDGES_DEG),
        pitch_yaw_deg=dict(
            pitch_edges=PITCH_EDGES_DEG.tolist(),
            yaw_edges=YAW_EDGES_DEG.tolist(),
            counts=pitch_yaw.astype(int).tolist(),
        ),
    )


def annotation_effort(num_annotations: int, num_labels: int) -> dict:
    """Manual 3D annotations against the labels they produced (paper: 105 for 28,191, a
    reduction of 99.6 % over annotating every instance)."""
    if num_annotations <= 0:
        raise ValueError(f"num_annotations must be positive, got {num_annotations}")
    return dict(
        annotations=int(num_annotations),
        labels=int(num_labels),
        labels_per_annotation=num_labels / num_annotations,
        reduction=1.0 - num_annotations / num_labels if num_labels else None,
    )


def _statistics(dataset: Dataset, max_occlusion, num_annotations) -> tuple[dict, dict]:
    collected = {s: _collect(dataset, s, max_occlusion) for s in dataset.info["splits"]}
    splits = {
        s: _split_statistics(c, dataset.info["trees"].get(s, [])) for s, c in collected.items()
    }
    fruits = set().union(*(c["fruit"] for c in collected.values()))
    total = dict(
        images=sum(v["images"] for v in splits.values()),
        labels=sum(v["labels"] for v in splits.values()),
        unique_fruits=len(fruits),
    )
    stats = dict(
        name=dataset.info["name"],
        source=dataset.info["source"],
        max_occlusion=max_occlusion,
        splits=splits,
        total=total,
    )
    if num_annotations is not None:
        stats["annotation_effort"] = annotation_effort(num_annotations, total["labels"])
    return stats, collected


def dataset_statistics(
    dataset, max_occlusion: float | None = None, num_annotations: int | None = None
) -> dict:
    """Per split: images, images with labels, labels, labels per image, trees, unique fruits
    (tree, fruit_id), sources, calyx-visible labels, occlusion mean/median/histogram, pitch and
    yaw histograms and the 2D pitch-yaw histogram (counts[pitch bin][yaw bin]); totals; and the
    annotation effort when `num_annotations` is given. Labels with occlusion > max_occlusion are
    left out of everything (None keeps all).

    Args:
      dataset: a `Dataset` or its folder.
    """
    dataset = dataset if isinstance(dataset, Dataset) else read_dataset(dataset)
    return _statistics(dataset, max_occlusion, num_annotations)[0]


def _save(fig, path: pathlib.Path) -> None:
    with atomic.writing(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)


def _plot(stats: dict, collected: dict, outdir: pathlib.Path) -> list[str]:
    """Writes orientation_SPLIT.png, orientation_3d.png and occlusion.png; returns the names."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = []
    for split, st in stats["splits"].items():
        fig = Figure(figsize=(13, 3.6))
        FigureCanvasAgg(fig)
        ax_p, ax_y, ax_2d = fig.subplots(1, 3, gridspec_kw=dict(width_ratios=[1, 1, 1.6]))
        for ax, key, label in ((ax_p, "pitch_deg", "pitch"), (ax_y, "yaw_deg", "yaw")):
            edges = np.asarray(st[key]["edges"])
            ax.bar(edges[:-1], st[key]["counts"], width=np.diff(edges), align="edge")
            ax.set(xlabel=f"{label} (deg)", ylabel="labels", xlim=(edges[0], edges[-1]))
        h = st["pitch_yaw_deg"]
        mesh = ax_2d.pcolormesh(h["yaw_edges"], h["pitch_edges"], np.asarray(h["counts"]))
        fig.colorbar(mesh, ax=ax_2d, label="labels")
        ax_2d.set(xlabel="yaw (deg)", ylabel="pitch (deg)")
        fig.suptitle(f"{stats['name']} {split}: orientations of {st['labels']} labels")
        fig.tight_layout()
        names.append(f"orientation_{split}.png")
        _save(fig, outdir / names[-1])

    fig = Figure(figsize=(6, 6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    rng = np.random.default_rng(0)
    for split, c in collected.items():
        axis = c["axis"]
        if len(axis) > _MAX_3D_POINTS:
            axis = axis[rng.choice(len(axis), _MAX_3D_POINTS, replace=False)]
        ax.scatter(axis[:, 0], axis[:, 1], axis[:, 2], s=2, label=split)
    ax.set(xlabel="x", ylabel="y", zlabel="z", title="fruit axes (camera frame)")
    ax.set_box_aspect((1, 1, 1))
    ax.legend()
    names.append("orientation_3d.png")
    _save(fig, outdir / names[-1])

    fig = Figure(figsize=(6, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for split, st in stats["splits"].items():
        h = st["occlusion"]["histogram"]
        ax.stairs(h["counts"], h["edges"], label=f"{split} ({st['labels']})")
    ax.set(xlabel="occlusion rate", ylabel="labels", title=f"{stats['name']}: occlusions")
    ax.legend()
    fig.tight_layout()
    names.append("occlusion.png")
    _save(fig, outdir / names[-1])
    return names


def write_statistics(
    dataset, outdir, num_annotations: int | None = None, max_occlusion: float | None = None
) -> dict:
    """Writes OUTDIR/stats.json (`dataset_statistics` plus "figures") and the figures
    orientation_SPLIT.png (pitch, yaw and 2D pitch-yaw histograms), orientation_3d.png (fruit
    axes on the unit sphere) and occlusion.png (occlusion histogram per split). Returns the
    statistics."""
    dataset = dataset if isinstance(dataset, Dataset) else read_dataset(dataset)
    outdir = pathlib.Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    stats, collected = _statistics(dataset, max_occlusion, num_annotations)
    stats["figures"] = _plot(stats, collected, outdir)
    atomic.write_json(outdir / "stats.json", stats, indent=1)
    return stats
