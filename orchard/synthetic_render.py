"""Exact rendering of the synthetic orchard by ray casting (Embree through embreex).

For any pinhole camera (K [3, 3], pixel centres at +0.5; cam_from_world [4, 4], OpenCV frame)
`Renderer.render` gives RGB, exact z-depth (camera-frame z of the surface seen through each
pixel centre, not the ray length), and the instance buffers: annotated fruit id, tree index and
material. Rays are cast with directions R^T K^-1 (u, v, 1), whose camera-frame z is 1, so the hit
parameter is the z-depth itself. `Renderer.fruit_mask` renders one fruit alone (no occluders)
for the true occlusion rate: occluded pixels / fruit pixels inside the image. `render(...,
tree=t)` renders tree t alone (the ground, posts and other trees let the rays through; their
shadows stay), as a tree's own splat is rendered for its novel views.

Embree works in float32; vertices are stored relative to the scene's centre, so positions are
exact to a few micrometres. Without embreex a (much slower) pure-trimesh intersector is used.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from orchard import synthetic_meshes as meshes
from orchard import synthetic_shading as shading
from orchard import synthetic_world as sw

try:
    from embreex import mesh_construction as _embree_mesh
    from embreex import rtcore as _embree_core
    from embreex import rtcore_scene as _embree_scene

    HAVE_EMBREE = True
except ImportError:  # pragma: no cover - exercised only where embreex is missing
    HAVE_EMBREE = False

_EMBREE_DEVICE = None


def _embree_device():
    """The process's one Embree device. A scene made without one opens its own device, and
    about a thousand live devices crash the process (the per-fruit scenes of a 24-tree orchard
    did)."""
    global _EMBREE_DEVICE
    if _EMBREE_DEVICE is None:
        _EMBREE_DEVICE = _embree_core.EmbreeDevice()
    return _EMBREE_DEVICE


class Intersector:
    """First-hit ray queries against a fixed triangle mesh (vertices [V, 3], faces [F, 3])."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray):
        self.origin = np.asarray(origin, np.float64)
        self.num_faces = len(faces)
        local = (np.asarray(vertices, np.float64) - self.origin).astype(np.float32)
        faces = np.ascontiguousarray(faces, dtype=np.int32)
        if HAVE_EMBREE:
            self._scene = _embree_scene.EmbreeScene(_embree_device())
            if len(faces):
                _embree_mesh.TriangleMesh(self._scene, np.ascontiguousarray(local), faces)
        else:
            import trimesh

            logging.warning("embreex not installed: falling back to slow trimesh ray casting")
            self._mesh = trimesh.Trimesh(local.astype(np.float64), faces, process=False)

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray, tfar: np.ndarray | None = None):
        """origins, dirs: [N, 3] world (dirs need not be unit). Returns face [N] (-1: miss),
        t [N] (hit = origin + t dir), u, v [N] barycentrics (hit = (1-u-v) v0 + u v1 + v v2)."""
        n = len(origins)
        if n == 0 or self.num_faces == 0:
            z = np.zeros(n, np.float32)
            return np.full(n, -1, np.int32), np.full(n, np.inf, np.float32), z, z
        o = np.ascontiguousarray(origins - self.origin, dtype=np.float32)
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        if HAVE_EMBREE:
            kwargs = {} if tfar is None else {"dists": np.ascontiguousarray(tfar, np.float32)}
            res = self._scene.run(o, d, output=1, **kwargs)
            face = res["primID"].astype(np.int32)
            t = np.where(face >= 0, res["tfar"], np.inf).astype(np.float32)
            return face, t, res["u"], res["v"]
        return self._trimesh_hit(o, d, tfar)

    def _trimesh_hit(self, o, d, tfar):  # pragma: no cover
        import trimesh

        face = np.full(len(o), -1, np.int32)
        t = np.full(len(o), np.inf, np.float32)
        u = np.zeros(len(o), np.float32)
        v = np.zeros(len(o), np.float32)
        tri, ray, loc = self._mesh.ray.intersects_id(
            o.astype(np.float64), d.astype(np.float64), multiple_hits=False, return_locations=True
        )
        if len(tri):
            tt = np.linalg.norm(loc - o[ray], axis=-1) / np.linalg.norm(d[ray], axis=-1)
            ok = np.ones(len(tri), bool) if tfar is None else tt < tfar[ray]
            tri, ray, loc, tt = tri[ok], ray[ok], loc[ok], tt[ok]
            bary = trimesh.triangles.points_to_barycentric(self._mesh.triangles[tri], loc)
            face[ray], t[ray], u[ray], v[ray] = tri, tt, bary[:, 1], bary[:, 2]
        return face, t, u, v


def camera_rays(K, cam_from_world, pixels_uv: np.ndarray):
    """Ray origins [N, 3] and directions [N, 3] (camera-frame z = 1) through pixel positions
    pixels_uv [N, 2] (continuous image coordinates; pixel centres at +0.5)."""
    K = np.asarray(K, np.float64)
    pose = np.asarray(cam_from_world, np.float64)
    rot = pose[:3, :3]
    d_cam = np.stack(
        [
            (pixels_uv[:, 0] - K[0, 2]) / K[0, 0],
            (pixels_uv[:, 1] - K[1, 2]) / K[1, 1],
            np.ones(len(pixels_uv)),
        ],
        -1,
    )
    centre = -rot.T @ pose[:3, 3]
    return np.broadcast_to(centre, d_cam.shape), d_cam @ rot


def pixel_grid(x0, y0, width, height, offset=(0.5, 0.5)) -> np.ndarray:
    """[height*width, 2] image coordinates of a pixel block's sample points (row-major)."""
    jj, ii = np.meshgrid(np.arange(x0, x0 + width), np.arange(y0, y0 + height))
    return np.stack([jj.ravel() + offset[0], ii.ravel() + offset[1]], -1).astype(np.float64)


@dataclasses.dataclass
class Render:
    """One rendered photo: rgb [H, W, 3] uint8; depth [H, W] float32 z-depth (m, 0 = sky);
    fruit [H, W] int32 annotated fruit id or -1; tree [H, W] int32 tree index or -1;
    material [H, W] uint8 (synthetic_world material ids, 0 = sky); face [H, W] int32 World
    face index or -1."""

    rgb: np.ndarray
    depth: np.ndarray
    fruit: np.ndarray
    tree: np.ndarray
    material: np.ndarray
    face: np.ndarray


class Renderer:
    """Ray caster and shader of one World (config.render settings)."""

    def __init__(self, world: sw.World, rc):
        self.world = world
        self.rc = rc
        lo, hi = world.vertices.min(0), world.vertices.max(0)
        self.origin = (lo + hi) / 2
        self.scene = Intersector(world.vertices, world.faces, self.origin)
        tri = world.vertices[world.faces]
        self.face_normals = meshes.normalize(
            np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ).astype(np.float32)
        self.sun = shading.sun_direction(rc)
        # Faces of annotated fruit keep their fruit id, all others -1 (also a world without fruit).
        annotated = np.zeros(len(world.face_fruit), bool)
        has_fruit = world.face_fruit >= 0
        annotated[has_fruit] = np.asarray(world.fruits.annotated, bool)[world.face_fruit[has_fruit]]
        self.public_fruit = np.where(annotated, world.face_fruit, -1).astype(np.int32)
        self._fruit_scenes: dict[int, Intersector] = {}
        self._tree_scenes: dict[int, tuple[Intersector, np.ndarray]] = {}

    def trace(self, origins, dirs, tfar=None, tree: int | None = None):
        """Chunked first-hit queries (see Intersector.first_hit) against the whole world, or
        against the faces of tree index `tree` alone (faces still World face indices)."""
        scene, index = (self.scene, None) if tree is None else self._tree_scene(int(tree))
        chunk = int(self.rc.chunk_rays)
        if len(origins) == 0:
            return scene.first_hit(np.zeros((0, 3)), np.zeros((0, 3)))
        outs = [
            scene.first_hit(
                origins[s : s + chunk],
                dirs[s : s + chunk],
                None if tfar is None else tfar[s : s + chunk],
            )
            for s in range(0, len(origins), chunk)
        ]
        face, t, u, v = (np.concatenate(x) for x in zip(*outs, strict=True))
        if index is not None:
            face = np.where(face >= 0, index[np.maximum(face, 0)], -1).astype(np.int32)
        return face, t, u, v

    def _tree_scene(self, tree: int) -> tuple[Intersector, np.ndarray]:
        """The faces of one tree (its wood, leaves and fruit) and their World face indices."""
        if tree not in self._tree_scenes:
            index = np.nonzero(self.world.face_tree == tree)[0].astype(np.int32)
            if not len(index):
                raise ValueError(f"the world has no tree {tree}")
            scene = Intersector(self.world.vertices, self.world.faces[index], self.origin)
            self._tree_scenes[tree] = (scene, index)
        return self._tree_scenes[tree]

    def shade(self, origins, dirs, face, t, u, v, footprint_scale):
        """Colours [N, 3] float32 of the rays' hits (sky where face < 0)."""
        w = self.world
        rgb = np.empty((len(face), 3), np.float32)
        miss = face < 0
        if np.any(miss):
            rgb[miss] = shading.sky_color(meshes.normalize(dirs[miss]), w.seed + 5)
        hit = np.nonzero(~miss)[0]
        if not len(hit):
            return rgb
        f = face[hit]
        tri = w.faces[f]
        bu, bv = u[hit, None], v[hit, None]
        bw = 1.0 - bu - bv
        pts = origins[hit] + t[hit, None].astype(np.float64) * dirs[hit]
        base = bw * w.colors[tri[:, 0]] + bu * w.colors[tri[:, 1]] + bv * w.colors[tri[:, 2]]
        normal = bw * w.normals[tri[:, 0]] + bu * w.normals[tri[:, 1]] + bv * w.normals[tri[:, 2]]
        fn = self.face_normals[f]
        d = dirs[hit]
        backface = np.sum(fn * d, -1) > 0
        flip = np.where(backface, -1.0, 1.0)[:, None].astype(np.float32)
        fn = fn * flip
        normal = meshes.normalize(normal * flip).astype(np.float32)
        # Smooth normals can face away from the viewer near silhouettes: bend them back.
        dn = meshes.normalize(d).astype(np.float32)
        bad = np.sum(normal * dn, -1) > 0
        normal[bad] = fn[bad]
        mat = w.face_material[f]
        footprint = (t[hit] * footprint_scale).astype(np.float32)
        col = shading.albedo(w, mat, f, pts, base, footprint, backface)
        front, back = self._sun_visibility(pts, fn, normal, mat)
        rgb[hit] = col * shading.lighting(self.rc, mat, normal, self.sun, front, back)[:, None]
        return rgb

    def _sun_visibility(self, pts, fn, normal, mat):
        """Shadow rays towards the sun: 1 where unoccluded (front = lit side, back = leaves lit
        from behind), 0 where a surface is in the way; 1 everywhere without shadows."""
        n = len(pts)
        front = np.ones(n, np.float32)
        back = np.ones(n, np.float32)
        if not self.rc.shadows:
            return front, back
        ndl = normal @ self.sun
        for sign, out, want in ((1.0, front, ndl > 0), (-1.0, back, (ndl < 0) & (mat == sw.LEAF))):
            idx = np.nonzero(want)[0]
            if not len(idx):
                continue
            o = pts[idx] + (sign * 2e-4) * fn[idx]
            face, *_ = self.trace(o, np.broadcast_to(self.sun, o.shape))
            out[idx] = (face < 0).astype(np.float32)
        return front, back

    def render(self, K, cam_from_world, width: int, height: int, tree: int | None = None) -> Render:
        """Renders a full photo (see Render). Pixel (i, j) samples image point (j+.5, i+.5) for
        depth and instances; colour is anti-aliased where the pixel straddles an edge (another
        object or a depth step beside it): there it is the mean of supersample^2 samples.
        tree: render that tree index alone (everything else is transparent but casts shadows)."""
        K = np.asarray(K, np.float64)
        uv = pixel_grid(0, 0, width, height)
        o, d = camera_rays(K, cam_from_world, uv)
        face, t, u, v = self.trace(o, d, tree=tree)
        scale = 1.0 / K[0, 0]
        rgb = self.shade(o, d, face, t, u, v, scale)
        ss = int(self.rc.supersample)
        if ss > 1:
            edge = np.nonzero(self._edges(face, t, height, width).ravel())[0]
            acc = np.zeros((len(edge), 3), np.float32)
            for a in range(ss):
                for b in range(ss):
                    off = ((b + 0.5) / ss - 0.5, (a + 0.5) / ss - 0.5)
                    o2, d2 = camera_rays(K, cam_from_world, uv[edge] + off)
                    acc += self.shade(o2, d2, *self.trace(o2, d2, tree=tree), scale / ss)
            rgb[edge] = acc / (ss * ss)
        hit = face >= 0
        fc = np.maximum(face, 0)
        shape = (height, width)
        mat = np.where(hit, self.world.face_material[fc], sw.SKY).astype(np.uint8)
        return Render(
            rgb=np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(height, width, 3),
            depth=np.where(hit, t, 0.0).astype(np.float32).reshape(shape),
            fruit=np.where(hit, self.public_fruit[fc], -1).astype(np.int32).reshape(shape),
            tree=np.where(hit, self.world.face_tree[fc], -1).astype(np.int32).reshape(shape),
            material=mat.reshape(shape),
            face=face.astype(np.int32).reshape(shape),
        )

    def _edges(self, face, t, height, width) -> np.ndarray:
        """[H, W] bool: pixels whose 4-neighbour shows another object or a >2% depth step."""
        key = np.where(face >= 0, self.world.face_object[np.maximum(face, 0)], -1)
        key = key.reshape(height, width)
        z = np.where(face >= 0, t, 1e6).reshape(height, width)
        edge = np.zeros((height, width), bool)
        for ax in (0, 1):
            a = [slice(None)] * 2
            b = [slice(None)] * 2
            a[ax], b[ax] = slice(0, -1), slice(1, None)
            a, b = tuple(a), tuple(b)
            step = (key[a] != key[b]) | (np.abs(z[a] - z[b]) > 0.02 * np.minimum(z[a], z[b]))
            edge[a] |= step
            edge[b] |= step
        return edge

    def _fruit_scene(self, slot: int) -> Intersector:
        if slot not in self._fruit_scenes:
            v, f, _ = self.world.fruit_mesh(slot)
            self._fruit_scenes[slot] = Intersector(v, f, self.world.fruits.center[slot])
        return self._fruit_scenes[slot]

    def fruit_bbox(self, slot: int, K, cam_from_world, width: int, height: int):
        """Pixel block (x0, y0, x1, y1), end exclusive, holding every pixel centre whose ray can
        hit the fruit (from its box corners), clipped to the image; None if it cannot be seen."""
        fr = self.world.fruits
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        corners = fr.center[slot] + (signs * fr.size[slot] / 2) @ fr.rotation[slot].T
        pose = np.asarray(cam_from_world, np.float64)
        pc = corners @ pose[:3, :3].T + pose[:3, 3]
        if np.all(pc[:, 2] <= 0):
            return None
        if np.any(pc[:, 2] <= 1e-6):
            x0, y0, x1, y1 = 0, 0, width, height
        else:
            uvs = pc[:, :2] / pc[:, 2:] * [K[0][0], K[1][1]] + [K[0][2], K[1][2]]
            x0 = max(int(np.ceil(uvs[:, 0].min() - 0.5)), 0)
            y0 = max(int(np.ceil(uvs[:, 1].min() - 0.5)), 0)
            x1 = min(int(np.floor(uvs[:, 0].max() - 0.5)) + 1, width)
            y1 = min(int(np.floor(uvs[:, 1].max() - 0.5)) + 1, height)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def fruit_mask(self, slot: int, K, cam_from_world, width: int, height: int):
        """The fruit rendered alone: (bbox (x0, y0, x1, y1), mask [y1-y0, x1-x0] bool), or None
        when no pixel centre of the image sees it."""
        res = self.fruit_depth(slot, K, cam_from_world, width, height)
        return None if res is None else (res[0], np.isfinite(res[1]))

    def fruit_depth(self, slot: int, K, cam_from_world, width: int, height: int):
        """The fruit rendered alone: (bbox (x0, y0, x1, y1), depth [y1-y0, x1-x0] float32, the
        camera-frame z of its surface, inf off it), or None when no pixel centre sees it."""
        box = self.fruit_bbox(slot, K, cam_from_world, width, height)
        if box is None:
            return None
        x0, y0, x1, y1 = box
        o, d = camera_rays(
            np.asarray(K, np.float64), cam_from_world, pixel_grid(x0, y0, x1 - x0, y1 - y0)
        )
        face, t, *_ = self._fruit_scene(slot).first_hit(np.ascontiguousarray(o), d)
        if not (face >= 0).any():
            return None
        depth = np.where(face >= 0, t, np.inf).astype(np.float32)  # t is z: rays have z = 1
        return box, depth.reshape(y1 - y0, x1 - x0)
