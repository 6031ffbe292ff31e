"""Tetrahedral meshes of closed lung surfaces, made by TetGen and cached on disk.

`tet_mesh`: TetGen (through the ``tetgen`` package; the TetGen library is AGPL-3.0) with the
input surface preserved (``Y``): the first ``n`` tet nodes are the surface vertices, in order.
Cached on disk by the surface's content hash. A cached entry is checked when read (shapes, the surface vertices first, tetrahedra in range and
not degenerate); a damaged one is discarded with a one-line note and recomputed.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lungbench.core.errors import MeshError
from lungbench.core.files import atomic_savez, read_checked_npz, user_cache_dir


@dataclass
class TetMesh:
    nodes: np.ndarray  # (N, 3), surface vertices first
    tets: np.ndarray  # (M, 4)
    n_surface: int

    @property
    def min_dihedral_deg(self) -> float:
        return float(dihedral_angles(self.nodes, self.tets).min())


def dihedral_angles(nodes, tets) -> np.ndarray:
    """``(M, 6)`` dihedral angles (degrees) of every tetrahedron."""
    P = nodes[tets]
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]
    normals = []
    for a, b, c in faces:
        n = np.cross(P[:, b] - P[:, a], P[:, c] - P[:, a])
        normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    out = []
    for i in range(4):
        for j in range(i + 1, 4):
            cos = -np.einsum("ij,ij->i", normals[i], normals[j])
            out.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.stack(out, axis=1)


def _cache_dir() -> Path:
    return user_cache_dir("tets")


def _read_cached_tets(path: Path, V: np.ndarray):
    """A cached tet mesh, checked on read (it loads; nodes finite and the surface vertices first,
    exactly; tetrahedra in range with positive volume); a damaged entry is deleted with a one-line
    note and ``None`` returned, so that it is recomputed."""
    def problem(arrays) -> str:
        nodes, tets = arrays["nodes"].astype(float), arrays["tets"]
        if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) < len(V) or tets.ndim != 2 or tets.shape[1] != 4 \
                or len(tets) == 0 or tets.dtype.kind not in "iu":
            return f"shapes {nodes.shape} and {tets.shape}"
        if not np.all(np.isfinite(nodes)) or not np.array_equal(nodes[: len(V)], V):
            return "nodes do not start with the surface vertices"
        if tets.min() < 0 or tets.max() >= len(nodes):
            return "tetrahedron indices out of range"
        P = nodes[tets]
        signed = np.einsum("ij,ij->i", np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), P[:, 3] - P[:, 0])
        return "" if np.all(signed > 0) or np.all(signed < 0) else "degenerate or inverted tetrahedra"

    arrays = read_checked_npz(path, ("nodes", "tets"), problem, "tet-mesh")
    if arrays is None:
        return None
    return TetMesh(arrays["nodes"].astype(float), arrays["tets"].astype(np.int64), len(V))


def tet_mesh(vertices: np.ndarray, faces: np.ndarray, min_ratio: float = 1.5, min_dihedral: float = 12.0,
             max_volume: float = 0.0, cache: bool = True) -> TetMesh:
    """A quality tet mesh of the closed surface(s), keeping the vertices (first, in order);
    ``max_volume`` > 0 bounds the tetrahedra's volume."""
    import tetgen

    from lungbench.core.native import native_output_silenced

    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int32)
    key = hashlib.sha256(V.tobytes() + F.tobytes() + f"{min_ratio},{min_dihedral},{max_volume},v1".encode()).hexdigest()[:20]
    path = _cache_dir() / f"{key}.npz"
    if cache and path.exists():
        cached = _read_cached_tets(path, V)
        if cached is not None:
            return cached
    try:
        switches = f"pq{min_ratio}/{min_dihedral}YQ" + (f"a{max_volume:.6g}" if max_volume > 0 else "")
        with native_output_silenced():  # the wrapper prints from C
            nodes, tets, *_ = tetgen.TetGen(V, F).tetrahedralize(switches=switches)
    except RuntimeError as exc:
        raise MeshError(f"TetGen could not mesh this surface ({exc}); check that it is closed and not self-intersecting") from None
    if len(nodes) < len(V) or np.abs(nodes[: len(V)] - V).max() > 0:
        raise MeshError("TetGen did not keep the surface vertices; the surface may self-intersect")
    mesh = TetMesh(np.asarray(nodes), np.asarray(tets, dtype=np.int64), len(V))
    if cache:
        atomic_savez(path, nodes=mesh.nodes, tets=mesh.tets)
    return mesh


#: each connected region of a solid is named by this many of its surface nodes' nearest mesh vertices
REGION_VOTES = 8


def node_lungs(tet: TetMesh, mesh) -> np.ndarray:
    """The lung (component of ``mesh``: the surface the solid was made from, or a finer copy of it)
    of each of ``tet``'s nodes. Each connected region of tetrahedra is one piece of a lung's solid,
    named by the lung of the mesh vertex nearest to most of its first `REGION_VOTES` surface nodes
    (found by brute force: no tree of a perhaps million-vertex mesh). Where the regions name fewer
    lungs than the mesh has (a solid whose lungs touch and merged), each node takes its own nearest
    mesh vertex's lung instead."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n, T = len(tet.nodes), np.asarray(tet.tets)
    pairs = np.concatenate([T[:, [i, j]] for i in range(4) for j in range(i + 1, 4)])
    graph = sp.csr_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    count, region = connected_components(graph, directed=False)
    surface = np.arange(min(tet.n_surface, n))
    name = np.zeros(count, dtype=np.int64)
    for r in range(count):
        voters = surface[region[surface] == r][:REGION_VOTES]
        if len(voters) == 0:  # a region with no surface node: its first node votes
            voters = np.flatnonzero(region == r)[:1]
        votes = [mesh.components[int(np.argmin(np.einsum("ij,ij->i", mesh.vertices - tet.nodes[k],
                                                            mesh.vertices - tet.nodes[k])))] for k in voters]
        name[r] = np.bincount(votes, minlength=mesh.n_components).argmax()
    if len(set(name.tolist())) == mesh.n_components:
        return name[region]
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(mesh.vertices).query(tet.nodes, workers=-1)
    return mesh.components[nearest]
