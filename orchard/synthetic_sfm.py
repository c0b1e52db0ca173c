"""Real structure from motion on the synthetic photos, measured against the true poses.

`run_sfm` runs pycolmap's SIFT extraction, exhaustive matching and incremental mapping on a
folder of photos, aligns the largest model to the true one by the similarity transform that
best maps its camera centres onto the true centres (Umeyama), and reports the registered
fraction and the pose errors. `ensure_sfm` does this once per orchard build (WORKDIR/sfm/).
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import shutil

import numpy as np

from gsplat_jax.io import atomic


def umeyama(src: np.ndarray, dst: np.ndarray):
    """Similarity (scale s, rotation R [3, 3], translation t [3]) minimising
    sum |s R src_i + t - dst_i|^2. src, dst: [N, 3], N >= 3 not collinear."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1
    rot = u @ e @ vt
    var = np.mean(np.sum(xs * xs, -1))
    scale = float(np.trace(np.diag(d) @ e) / var)
    return scale, rot, mu_d - scale * rot @ mu_s


def pose_errors(estimated: dict, truth: dict):
    """Aligns estimated poses to true ones and measures them.

    estimated, truth: name -> cam_from_world [4, 4]. Returns dict with the similarity and the
    per-image rotation errors (deg) and camera-centre errors (m, in the true frame)."""
    names = sorted(set(estimated) & set(truth))
    if len(names) < 3:
        return dict(aligned=len(names), scale=None, rotation_error_deg=[], position_error_m=[])

    def centre(p):
        return -p[:3, :3].T @ p[:3, 3]

    ce = np.stack([centre(estimated[n]) for n in names])
    ct = np.stack([centre(truth[n]) for n in names])
    s, rot, t = umeyama(ce, ct)
    pos_err = np.linalg.norm((s * ce @ rot.T + t) - ct, axis=-1)
    rot_err = []
    for n in names:
        # world_est = s R world_true... camera rotation in the true frame: R_est @ R^T.
        r_aligned = estimated[n][:3, :3] @ rot.T
        cos = (np.trace(r_aligned @ truth[n][:3, :3].T) - 1) / 2
        rot_err.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    return dict(
        aligned=len(names),
        scale=s,
        rotation=rot.tolist(),
        translation=t.tolist(),
        rotation_error_deg=rot_err,
        position_error_m=pos_err.tolist(),
    )


def _poses(rec) -> dict:
    out = {}
    for image in rec.images.values():
        if image.has_pose:
            m = np.eye(4)
            m[:3, :] = image.cam_from_world().matrix()
            out[image.name] = m
    return out


def run_sfm(image_dir, out_dir, true_model_dir, sc, seed: int = 0) -> dict:
    """SfM on image_dir into out_dir (database.db, sparse/0); returns the report (see module).

    sc: config.sfm (max_num_features, fix_intrinsics, num_threads, max_pose_error_m). The true
    model's camera gives the intrinsics prior (kept fixed when fix_intrinsics)."""
    import pycolmap

    image_dir, out_dir = pathlib.Path(image_dir), pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    truth = pycolmap.Reconstruction(str(true_model_dir))
    cam = next(iter(truth.cameras.values()))
    db = out_dir / "database.db"
    if db.exists():
        db.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{x:.6f}" for x in cam.params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = int(sc.num_threads)
    extraction.use_gpu = False
    extraction.sift.max_num_features = int(sc.max_num_features)
    extraction.sift.peak_threshold = float(sc.peak_threshold)
    pycolmap.extract_features(
        db, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
        extraction_options=extraction, device=pycolmap.Device.cpu,
    )  # fmt: skip
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = int(sc.num_threads)
    matching.use_gpu = False
    matching.guided_matching = bool(sc.guided_matching)
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(sc.num_threads)
    opts.random_seed = int(seed)
    opts.ba_refine_focal_length = not sc.fix_intrinsics
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.min_num_matches = int(sc.min_num_matches)
    opts.mapper.init_min_num_inliers = int(sc.init_min_num_inliers)
    opts.mapper.init_min_tri_angle = float(sc.init_min_tri_angle_deg)
    opts.mapper.abs_pose_min_num_inliers = int(sc.abs_pose_min_num_inliers)
    models_dir = out_dir / "models"
    models_dir.mkdir(exist_ok=True)
    maps = pycolmap.incremental_mapping(db, image_dir, models_dir, opts)
    n_images = len([p for p in image_dir.iterdir() if p.suffix.lower() in (".png", ".jpg")])
    report = dict(images=n_images, registered=0, models=len(maps))
    if maps:
        best = max(maps.values(), key=lambda r: r.num_reg_images())
        (out_dir / "sparse" / "0").mkdir(parents=True, exist_ok=True)
        best.write(str(out_dir / "sparse" / "0"))
        err = pose_errors(_poses(best), _poses(truth))
        rot_e, pos_e = np.array(err["rotation_error_deg"]), np.array(err["position_error_m"])
        report.update(
            registered=int(best.num_reg_images()),
            points3D=int(best.num_points3D()),
            mean_reprojection_error_px=float(best.compute_mean_reprojection_error()),
            scale=err["scale"],
            rotation_error_deg_median=float(np.median(rot_e)) if len(rot_e) else None,
            rotation_error_deg_max=float(rot_e.max()) if len(rot_e) else None,
            position_error_m_median=float(np.median(pos_e)) if len(pos_e) else None,
            position_error_m_max=float(pos_e.max()) if len(pos_e) else None,
            within_tolerance=int(np.sum(pos_e <= sc.max_pose_error_m)),
        )
    report["registered_fraction"] = report["registered"] / max(n_images, 1)
    shutil.rmtree(models_dir, ignore_errors=True)
    return report


def ensure_sfm(workdir, config) -> dict:
    """Runs SfM on WORKDIR/images once (WORKDIR/sfm/, written atomically); returns the report."""
    workdir = pathlib.Path(workdir)
    final = workdir / "sfm"
    report_path = final / "report.json"
    settings = dict(config.sfm.to_dict())
    if report_path.exists():
        old = json.loads(report_path.read_text())
        if old.get("settings") == settings:
            logging.info("orchard: reusing SfM in %s", final)
            return old
    for stale in workdir.glob(".sfm.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = workdir / f".sfm.tmp-{os.getpid()}"
    report = run_sfm(workdir / "images", tmp, workdir / "sparse" / "0", config.sfm, config.seed)
    report["settings"] = settings
    (tmp / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    atomic.replace_folder(tmp, final)
    logging.info(
        "orchard: SfM %s", json.dumps({k: v for k, v in report.items() if k != "settings"})
    )
    return report
