"""The chain shared by the sweeps, as cached stages (experiments.stages): scene -> splat ->
datasets. Each returns the finished stage; the sweeps add training, evaluation and reports.

  WORKDIR/orchard-KEY/orchard/      the synthetic orchard (config.scene.kind == 'synthetic')
  WORKDIR/splat-KEY/splat.ply       the trained 3DGS-MCMC splat (+ its eval/, checkpoints/)
  WORKDIR/datasets-KEY/             orchard.build output: original/, rendered/, reports
  WORKDIR/rendered_subset-KEY/      the rendered dataset subsampled to the original's labels

A user's scene (config.scene.kind == 'colmap': images/, sparse/0/, trees.json and annotations
named in config.dataset.annotations) takes the orchard's place; a given config.splat_ply skips
the reconstruction.
"""

from __future__ import annotations

import pathlib

import ml_collections

from experiments import stages
from experiments.stages import Stage


def _copy(config) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(config.to_dict())


def scene_stage(workdir, config) -> tuple[pathlib.Path, Stage | None]:
    """(scene folder, its stage or None for a user's scene)."""
    scene = config.scene
    if scene.kind == "colmap":
        path = pathlib.Path(scene.path).expanduser().absolute()
        if not (path / "sparse").is_dir() or not (path / "images").is_dir():
            raise ValueError(
                f"{path}: a scene needs images/ and sparse/ (the model in sparse/0/ or sparse/; "
                "config.scene.path)"
            )
        return path, None
    if scene.kind != "synthetic":
        raise ValueError(f"config.scene.kind must be 'synthetic' or 'colmap', got {scene.kind!r}")
    from orchard import synthetic

    def build(out: pathlib.Path):
        info = synthetic.make_orchard(scene.orchard, out / "orchard")
        return dict(counts=info.get("counts"))

    stage = stages.run_stage(workdir, "orchard", scene.orchard, build)
    return stage.path / "orchard", stage


def splat_stage(workdir, config, scene_dir: pathlib.Path, parent: Stage | None):
    """(splat PLY path, its stage or None when config.splat_ply names one)."""
    if config.splat_ply:
        path = pathlib.Path(config.splat_ply).expanduser().absolute()
        if not path.is_file():
            raise ValueError(f"config.splat_ply: {path} does not exist")
        return path, None
    from gsplat_jax.train import train_and_evaluate

    splat = _copy(config.splat)
    splat.data = ""  # the scene comes from the parent stage (its key covers it)
    parents = (parent,) if parent is not None else ()
    key_config = dict(splat=splat.to_dict(), scene=str(scene_dir) if parent is None else "")

    def build(out: pathlib.Path):
        run = _copy(splat)
        run.data = str(scene_dir)
        result = train_and_evaluate(run, str(out))
        return {k: result[k] for k in ("psnr", "ssim", "num_gaussians", "seconds_per_step")}

    stage = stages.run_stage(workdir, "splat", key_config, build, parents)
    return stage.path / "splat.ply", stage


def dataset_stage(workdir, config, scene_dir, scene: Stage | None, splat_path, splat) -> Stage:
    """The original and rendered datasets (orchard.build.build_datasets). Inputs that come
    from stages enter the key through the stages' keys, outside inputs through their paths."""
    from orchard import build as build_lib

    cfg = _copy(config.dataset)
    key_config = cfg.to_dict()
    key_config.update(
        orchard="" if scene is not None else str(scene_dir),
        splat="" if splat is not None else str(splat_path),
    )

    def build(out: pathlib.Path):
        run = _copy(cfg)
        run.orchard, run.splat = str(scene_dir), str(splat_path)
        summary = build_lib.build_datasets(run, out)
        return {k: summary[k] for k in ("num_annotations", "timings") if k in summary}

    parents = tuple(p for p in (scene, splat) if p is not None)
    return stages.run_stage(workdir, "datasets", key_config, build, parents)


def rendered_subset_stage(workdir, config, datasets: Stage) -> Stage:
    """The rendered dataset subsampled to the original train split's label count (all labels),
    so that both sources train on as many labels (paper section 2.4.1)."""
    from orchard.dataset import read_dataset
    from orchard.dataset_sampling import subsample

    key_config = dict(seed=int(config.seed))

    def build(out: pathlib.Path):
        original = read_dataset(datasets.path / "original")
        rendered = read_dataset(datasets.path / "rendered")
        reference = original.num_labels("train")
        available = rendered.num_labels("train")
        fraction = min(1.0, available / max(reference, 1))
        subsample(rendered, out / "rendered", fraction, reference_labels=reference,
                  seed=int(config.seed), name="rendered_subset")  # fmt: skip
        return dict(reference_labels=reference, rendered_labels=available, fraction=fraction)

    return stages.run_stage(workdir, "rendered_subset", key_config, build, (datasets,))


def prepare(workdir, config) -> dict:
    """Runs the scene, splat and dataset stages; -> {role: (dataset path, its stage)} for the
    roles 'original', 'rendered' (subsampled) and 'rendered_full', and 'datasets' (the stage)."""
    scene_dir, scene = scene_stage(workdir, config)
    splat_path, splat = splat_stage(workdir, config, scene_dir, scene)
    datasets = dataset_stage(workdir, config, scene_dir, scene, splat_path, splat)
    subset = rendered_subset_stage(workdir, config, datasets)
    return dict(
        original=(datasets.path / "original", datasets),
        rendered=(subset.path / "rendered", subset),
        rendered_full=(datasets.path / "rendered", datasets),
        datasets=datasets,
    )
