"""A hand-built world for exact ray-casting checks: a post plane at z = 1 with a square hole
(half size HOLE) in front of a sphere fruit of tree 0 (radius RADIUS, centre z = SPHERE_Z, axis
-z, calyx at its nearest point), seen by an identity camera (W x H, focal F)."""

import numpy as np
import trimesh

from configs import orchard as orchard_config
from orchard import synthetic_capture as capture
from orchard import synthetic_render as sr
from orchard import synthetic_world as sw

W, H, F = 120, 100, 100.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
HOLE = 0.1  # half size of the square hole in the plane at z = 1
PLANE_Z, SPHERE_Z, RADIUS = 1.0, 3.0, 0.5


def plane_with_hole(h, z, outer=2.0):
    """Vertices [16, 3] and faces [16, 3] of the square plane (half size outer) at depth z
    with a square hole of half size h."""
    xs = [-outer, -h, h, outer]
    verts, faces = [], []
    for i in range(3):
        for j in range(3):
            if i == 1 and j == 1:
                continue  # the hole
            k = len(verts)
            verts += [[xs[i], xs[j], z], [xs[i + 1], xs[j], z], [xs[i + 1], xs[j + 1], z],
                      [xs[i], xs[j + 1], z]]  # fmt: skip
            faces += [[k, k + 1, k + 2], [k, k + 2, k + 3]]
    return np.array(verts), np.array(faces)


def hole_scene():
    """(renderer, its full render through the identity camera, that camera as a Photo)."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    centre = np.array([0.0, 0.0, SPHERE_Z])
    axis = np.array([0.0, 0.0, -1.0])
    rot = np.stack([axis, [1.0, 0, 0], np.cross(axis, [1.0, 0, 0])], -1)
    pv, pf = plane_with_hole(HOLE, PLANE_Z)
    world = sw.custom_world(
        [
            dict(vertices=pv, faces=pf, material=sw.POST),
            dict(
                vertices=sphere.vertices + centre, faces=sphere.faces, material=sw.FRUIT, fruit=0,
                tree=0, center=centre, rotation=rot, size=[2 * RADIUS] * 3,
                calyx=centre + RADIUS * axis, normals=sphere.vertex_normals,
            ),
        ]
    )  # fmt: skip
    config = orchard_config.get_config("smoke")
    renderer = sr.Renderer(world, config.render)
    photo = capture.Photo("hole.png", K, np.eye(4), W, H)
    return renderer, renderer.render(K, np.eye(4), W, H), photo
