"""Plain geometry on triangle surfaces: arrays in, arrays out.

``V : (n, 3) float`` vertex positions, ``F : (m, 3) int`` faces (counter-clockwise seen from
outside for an outward mesh).
"""
from __future__ import annotations

import numpy as np


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise ``a × b`` of ``(m, 3)`` arrays: the bits of ``np.cross``, in about half its time
    (no axis shuffling, products into the output's columns)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.multiply(a1, b2, out=out[..., 0])
    out[..., 0] -= a2 * b1
    np.multiply(a2, b0, out=out[..., 1])
    out[..., 1] -= a0 * b2
    np.multiply(a0, b1, out=out[..., 2])
    out[..., 2] -= a1 * b0
    return out


def row_norms(v: np.ndarray) -> np.ndarray:
    """``(m,)`` Euclidean length of each row of ``v : (m, k)``: ``np.linalg.norm(v, axis=1)`` in
    about a third of its time (one fused multiply-add pass instead of a squared temporary)."""
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def face_corners(V: np.ndarray, F: np.ndarray):
    """The three corner arrays ``(m, 3)`` of every face."""
    return V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]


def face_area_vectors(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``(m, 3)``: face normal times face area (half the edge cross product)."""
    a, b, c = face_corners(V, F)
    return 0.5 * cross(b - a, c - a)


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    """Enclosed volume by the divergence theorem; positive for an outward closed mesh.

    A unit right tetrahedron gives 1/6, and the sign flips with the orientation.
    """
    a, b, c = face_corners(V, F)
    return float(np.einsum("ij,ij->", a, cross(b, c)) / 6.0)


def volume_gradient(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``(n, 3)``: the exact gradient dV/dx_i of `signed_volume`.

    For face (i, j, k) the term ``x_i · (x_j × x_k) / 6`` contributes ``x_j × x_k / 6`` to
    vertex i (and cyclically); on a closed mesh this equals a third of the area-weighted normal.
    """
    a, b, c = face_corners(V, F)
    g = np.zeros_like(V, dtype=float)
    np.add.at(g, F[:, 0], cross(b, c))
    np.add.at(g, F[:, 1], cross(c, a))
    np.add.at(g, F[:, 2], cross(a, b))
    return g / 6.0


def scatter_faces_to_vertices(F: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum a per-face value (``(m,)`` or ``(m, k)``) into each of the face's three vertices."""
    values = np.asarray(values, dtype=float)
    out = np.zeros((n,) + values.shape[1:])
    for corner in range(3):
        if values.ndim == 1:
            out += np.bincount(F[:, corner], weights=values, minlength=n)
        else:
            for k in range(values.shape[1]):
                out[:, k] += np.bincount(F[:, corner], weights=values[:, k], minlength=n)
    return out


def triangle_quality(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``(m,)`` shape quality ``4√3·area / Σ edge²``: 1 for equilateral, 0 for degenerate."""
    return _quality(*face_corners(V, F))


def surface_measures(V: np.ndarray, F: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``(signed_volume, face_area_vectors, triangle_quality)`` from one gather of the corners
    (the per-frame metrics of a large mesh; each alone gathers them again)."""
    a, b, c = face_corners(V, F)
    volume = float(np.einsum("ij,ij->", a, cross(b, c)) / 6.0)
    ab, ac = b - a, c - a
    area_vectors = 0.5 * cross(ab, ac)
    return volume, area_vectors, _quality_of(area_vectors, ab, ac, c - b)


def _quality(a, b, c) -> np.ndarray:
    ab, ac = b - a, c - a
    return _quality_of(0.5 * cross(ab, ac), ab, ac, c - b)


def _quality_of(area_vectors, ab, ac, bc) -> np.ndarray:
    """``4√3·area / Σ edge²`` from a face's area vector and its three edge vectors."""
    edge2 = np.einsum("ij,ij->i", ab, ab)
    edge2 += np.einsum("ij,ij->i", ac, ac)
    edge2 += np.einsum("ij,ij->i", bc, bc)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = 4.0 * np.sqrt(3.0) * row_norms(area_vectors) / edge2
    return np.nan_to_num(q, nan=0.0)


def cubic_volume_coefficients(V0: np.ndarray, W: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Coefficients ``c`` with ``volume(V0 + s·W) = c[0] + c[1] s + c[2] s² + c[3] s³``.

    Every vertex moves linearly in the one scalar s, and each face's volume term is a triple
    product of three such points, so the enclosed volume is exactly a cubic in s.
    """
    a, b, c = face_corners(V0, F)
    da, db, dc = face_corners(W, F)

    def dot(x, y):
        return float(np.einsum("ij,ij->", x, y))

    # (a + s·da)·((b + s·db) × (c + s·dc)), expanded with four cross products
    bc, dbdc = cross(b, c), cross(db, dc)
    mixed = cross(db, c)
    mixed += cross(b, dc)
    c0 = dot(a, bc)
    c1 = dot(da, bc) + dot(a, mixed)
    c2 = dot(da, mixed) + dot(a, dbdc)
    c3 = dot(da, dbdc)
    return np.array([c0, c1, c2, c3]) / 6.0


def surface_interpolation(V: np.ndarray, F: np.ndarray, points: np.ndarray, candidates: int = 6):
    """``(faces, barycentric)``: for each point, the nearest of its ``candidates`` closest
    triangles (by centroid) and the barycentric coordinates of the point's projection onto it,
    clamped to the triangle. Values on the surface then interpolate as ``Σ_k b_k·f[F[face, k]]``.

    Each face's edge vectors and Gram matrix are computed once (not once a candidate point), and
    the centroid tree is queried on every core this process may use (the neighbours, so the
    answer, do not depend on how many)."""
    from scipy.spatial import cKDTree

    a, b, c = face_corners(V, F)
    e1, e2 = b - a, c - a
    d11, d12, d22 = np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2), np.einsum("ij,ij->i", e2, e2)
    det = d11 * d22 - d12 * d12
    _, near = cKDTree((a + b + c) / 3.0).query(points, k=min(candidates, len(F)), workers=-1)
    near = near.reshape(len(points), -1)
    best_face = np.zeros(len(points), dtype=np.int64)
    best_bary = np.zeros((len(points), 3))
    best_dist = np.full(len(points), np.inf)
    for j in range(near.shape[1]):
        f = near[:, j]
        d = points - a[f]
        fe1, fe2 = e1[f], e2[f]
        r1, r2 = np.einsum("ij,ij->i", d, fe1), np.einsum("ij,ij->i", d, fe2)
        g11, g12, g22, g = d11[f], d12[f], d22[f], det[f]
        u = (g22 * r1 - g12 * r2) / g
        v = (g11 * r2 - g12 * r1) / g
        bary = np.empty((len(points), 3))
        np.maximum(1 - u - v, 0.0, out=bary[:, 0])
        np.maximum(u, 0.0, out=bary[:, 1])
        np.maximum(v, 0.0, out=bary[:, 2])
        bary /= bary.sum(axis=1, keepdims=True)
        # the clamped point a + b₁·e1 + b₂·e2, its offset from the point: d − b₁·e1 − b₂·e2
        d -= bary[:, 1:2] * fe1
        d -= bary[:, 2:] * fe2
        dist = np.einsum("ij,ij->i", d, d)
        better = dist < best_dist
        best_face[better], best_bary[better], best_dist[better] = f[better], bary[better], dist[better]
    return best_face, best_bary
