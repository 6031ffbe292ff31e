"""Warp kernels for the per-mesh work of a prepare on the device: the exact volume cubic's
per-face terms and the star-shape check, so a GPU prepare does not wait on host gathers and
cross products over millions of faces.

* :func:`cubic_terms`: per face, the four coefficients of ``a(s)·(b(s) × c(s))`` with every
  corner ``x⁰ + s·w`` (:func:`lungbench.geometry.surface.cubic_volume_coefficients`, before the
  sum and the 1/6), in float64. The host sums them (per lung where there are several), so the
  result does not depend on the order threads finish.
* :func:`faces_facing_inwards`: the number of faces of each lung whose area vector points
  towards the lung's centre (:func:`lungbench.numerics.directions.star_shaped_lungs` is that
  count being zero); an integer count, the same whatever the order.
"""
from __future__ import annotations

import numpy as np

from lungbench.numerics.kernels.warp_runtime import check_device, warp

wp = warp()


@wp.kernel
def face_cubic_terms(rest: wp.array(dtype=wp.vec3d), velocity: wp.array(dtype=wp.vec3d), faces: wp.array(dtype=wp.vec3i),
                     out: wp.array2d(dtype=wp.float64)):
    f = wp.tid()
    t = faces[f]
    a, b, c = rest[t[0]], rest[t[1]], rest[t[2]]
    da, db, dc = velocity[t[0]], velocity[t[1]], velocity[t[2]]
    bc = wp.cross(b, c)
    dbdc = wp.cross(db, dc)
    mixed = wp.cross(db, c) + wp.cross(b, dc)
    out[f, 0] = wp.dot(a, bc)
    out[f, 1] = wp.dot(da, bc) + wp.dot(a, mixed)
    out[f, 2] = wp.dot(da, mixed) + wp.dot(a, dbdc)
    out[f, 3] = wp.dot(da, dbdc)


@wp.kernel
def count_inward_faces(x: wp.array(dtype=wp.vec3d), faces: wp.array(dtype=wp.vec3i), face_lung: wp.array(dtype=wp.int32),
                       centres: wp.array(dtype=wp.vec3d), count: wp.array(dtype=wp.int32)):
    f = wp.tid()
    t = faces[f]
    a = x[t[0]]
    area = wp.cross(x[t[1]] - a, x[t[2]] - a)
    lung = face_lung[f]
    if not (wp.dot(a - centres[lung], area) > wp.float64(0.0)):
        wp.atomic_add(count, lung, 1)


def _vec3d(a: np.ndarray, device: str):
    return wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=wp.vec3d, device=device)


def cubic_terms(rest: np.ndarray, velocity: np.ndarray, faces: np.ndarray, device: str) -> np.ndarray:
    """``(m, 4)`` per-face cubic terms (see the module docstring), computed on ``device``."""
    device = check_device(device)
    F = wp.array(np.ascontiguousarray(faces, dtype=np.int32), dtype=wp.vec3i, device=device)
    out = wp.empty((len(faces), 4), dtype=wp.float64, device=device)
    wp.launch(face_cubic_terms, dim=len(faces), inputs=[_vec3d(rest, device), _vec3d(velocity, device), F, out],
              device=device)
    return out.numpy()


def faces_facing_inwards(vertices: np.ndarray, faces: np.ndarray, components: np.ndarray, device: str) -> np.ndarray:
    """``(lungs,)`` the count of each lung's faces that face its centre (the mean of its vertices)."""
    device = check_device(device)
    components = np.asarray(components)
    lungs = int(components.max()) + 1
    if lungs == 1:
        centres = vertices.mean(axis=0, keepdims=True)
    else:
        centres = np.stack([vertices[components == c].mean(axis=0) for c in range(lungs)])
    count = wp.zeros(lungs, dtype=wp.int32, device=device)
    wp.launch(count_inward_faces, dim=len(faces),
              inputs=[_vec3d(vertices, device), wp.array(np.ascontiguousarray(faces, dtype=np.int32), dtype=wp.vec3i,
                                                          device=device),
                      wp.array(components[faces[:, 0]].astype(np.int32), dtype=wp.int32, device=device),
                      _vec3d(centres, device), count], device=device)
    return count.numpy()
