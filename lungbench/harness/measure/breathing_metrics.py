"""Physiological measurements of a breath, from the rest mesh and a surface displacement.

Everything here is read from positions, as the other metrics are (a method never grades
itself). Per lung (mesh component), in the patient frame (``up`` = superior, ``anterior``;
RAS by default: +z and +y), with ``gravity`` the posture's direction of gravity:

* ``diaphragm_excursion_mm`` — the descent of the diaphragmatic surface: the area-weighted mean
  of ``−u·up`` over the faces whose rest outward normal points down (``n·up < −0.6``);
* ``diaphragm_dome_mm`` — the descent of the dome's crown: the same mean over the highest fifth
  (by area) of those faces. M-mode ultrasound (Boussuges 2009) reads the excursion at one point
  of the dome, not the surface's mean: a method whose descent peaks at the dome and tapers to
  the costophrenic edge scores higher here than on the mean. NaN where the base is no dome
  (convex, like an egg's: its highest down-facing faces are the rim, further from the base's
  centre in the horizontal plane than the base's faces are on average);
* ``apex_motion_mm`` — mean ``|u|`` over the vertices in the top 10 % of the lung's height;
* ``anterior_motion_mm`` — the area-weighted mean of ``u·anterior`` over the faces facing
  forward (``n·anterior > 0.6``): the anterior costal surface that follows the chest wall;
* ``lower_third_cc_mm`` / ``upper_third_cc_mm`` — the volume-weighted mean cranio-caudal motion
  ``|u·up|`` of the points inside the lowest / highest third of the lung's height (tumour-like
  points), and ``lower_upper_cc_ratio``;
* ``mean_displacement_mm`` — the volume-weighted mean ``|u|`` over the lung's volume;
* ``dependent_volume_change`` / ``nondependent_volume_change`` — the relative volume gained by
  the most / least dependent third along gravity (``ΔV/V``), and their ratio
  ``dependent_ventilation_ratio``.

The volume measures need the displacement inside the lung. Surface methods give only the
surface, so every method's surface displacement is extended *harmonically* into a tetrahedral
mesh of the lung (the same cached TetGen mesh the FEM reference uses: a P1 Laplace solve with
the surface displacement as Dirichlet data), and every method — FEM included — is measured on
that extension, so that interior points compare like with like. Above ``max_tet_vertices``
surface vertices the tet mesh is made from a decimated copy of the surface and the Dirichlet
data interpolated onto it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lungbench.geometry.mesh import Mesh
from lungbench.geometry.decimation import coarser
from lungbench.numerics.tet_mesh import node_lungs
from lungbench.geometry.surface import surface_interpolation
from lungbench.numerics.tet_mesh import TetMesh, tet_mesh

UP = np.array([0.0, 0.0, 1.0])  # RAS: superior
ANTERIOR = np.array([0.0, 1.0, 0.0])  # RAS: anterior
FACING = 0.6  # |cos| of the angle between a face normal and the axis it faces along
APEX_FRACTION = 0.10  # the top of the lung's height taken as its apex
DOME_FRACTION = 0.20  # the highest part of the diaphragmatic surface (by area) taken as the dome's crown
SURFACE_QUANTITIES = ("diaphragm_excursion_mm", "diaphragm_dome_mm", "apex_motion_mm", "anterior_motion_mm")
VOLUME_QUANTITIES = ("lower_third_cc_mm", "upper_third_cc_mm", "lower_upper_cc_ratio", "mean_displacement_mm",
                     "dependent_volume_change", "nondependent_volume_change", "dependent_ventilation_ratio")
QUANTITIES = SURFACE_QUANTITIES + VOLUME_QUANTITIES


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _heights(points: np.ndarray, reference_points: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Height of ``points`` along ``axis`` as a fraction of ``reference_points``' extent (0 lowest)."""
    z = reference_points @ axis
    return (points @ axis - z.min()) / (z.max() - z.min())


def surface_measures(mesh: Mesh, u: np.ndarray, up=UP, anterior=ANTERIOR) -> list[dict]:
    """One dict per lung with `SURFACE_QUANTITIES` (mm)."""
    up, anterior = _unit(up), _unit(anterior)
    u = np.asarray(u, dtype=float)
    normals = mesh.face_area_vectors / np.maximum(mesh.face_areas, 1e-300)[:, None]
    face_u = u[mesh.faces].mean(axis=1)
    face_lung = mesh.components[mesh.faces[:, 0]]
    face_centre = mesh.vertices[mesh.faces].mean(axis=1)
    face_height = face_centre @ up
    out = []
    for c in range(mesh.n_components):
        lung = face_lung == c
        diaphragm = lung & (normals @ up < -FACING)
        front = lung & (normals @ anterior > FACING)
        idx = np.flatnonzero(mesh.components == c)
        h = _heights(mesh.vertices[idx], mesh.vertices[idx], up)
        apex = idx[h >= 1.0 - APEX_FRACTION]
        crown = _dome_crown(np.flatnonzero(diaphragm), face_centre, face_height, mesh.face_areas, up)
        out.append({
            "diaphragm_excursion_mm": _weighted(-(face_u[diaphragm] @ up), mesh.face_areas[diaphragm]),
            "diaphragm_dome_mm": _weighted(-(face_u[crown] @ up), mesh.face_areas[crown]),
            "apex_motion_mm": float(np.linalg.norm(u[apex], axis=1).mean()),
            "anterior_motion_mm": _weighted(face_u[front] @ anterior, mesh.face_areas[front]),
        })
    return out


def _dome_crown(base: np.ndarray, centre: np.ndarray, height: np.ndarray, area: np.ndarray, up) -> np.ndarray:
    """The crown of the diaphragmatic dome among the ``base`` faces: the highest
    `DOME_FRACTION` of their area; none when the base is convex (that band is its rim)."""
    crown = _highest_by_area(base, height, area, DOME_FRACTION)
    if len(crown) == 0:
        return crown
    middle = np.average(centre[base], axis=0, weights=area[base])
    flat = centre - middle
    flat -= np.outer(flat @ up, up)  # horizontal offsets from the base's centre
    radius = np.linalg.norm(flat, axis=1)
    if np.average(radius[crown], weights=area[crown]) > np.average(radius[base], weights=area[base]):
        return crown[:0]
    return crown


def _highest_by_area(faces: np.ndarray, height: np.ndarray, area: np.ndarray, fraction: float) -> np.ndarray:
    """The highest of ``faces`` holding ``fraction`` of their area (at least the highest one)."""
    if len(faces) == 0:
        return faces
    order = faces[np.argsort(-height[faces], kind="stable")]
    covered = np.cumsum(area[order])
    return order[: int(np.searchsorted(covered, fraction * covered[-1])) + 1]


def _weighted(values: np.ndarray, weights: np.ndarray) -> float:
    return float(np.sum(values * weights) / np.sum(weights)) if np.sum(weights) > 0 else float("nan")


# ---- the volume: a tet mesh and the harmonic extension ---------------------------------------
@dataclass
class VolumeMesh:
    """A tet mesh of the lung(s) with what the measures need, and a factorized P1 Laplacian."""

    tet: TetMesh
    lung: np.ndarray  # (N,) the lung of each node
    tet_lung: np.ndarray  # (M,)
    tet_volume: np.ndarray  # (M,) rest volumes
    surface_face: np.ndarray | None  # coarse surface: the fine face and barycentrics of each boundary node
    surface_bary: np.ndarray | None
    _interior: np.ndarray = None
    _coupling: sp.csr_matrix = None
    _solve = None

    @property
    def n_nodes(self) -> int:
        return len(self.tet.nodes)

    def boundary_values(self, mesh: Mesh, u: np.ndarray) -> np.ndarray:
        """The surface displacement at the tet mesh's surface nodes."""
        if self.surface_face is None:
            return np.asarray(u, dtype=float)
        return np.einsum("ik,ikj->ij", self.surface_bary, np.asarray(u, dtype=float)[mesh.faces[self.surface_face]])


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """``(M,)`` signed volumes (positive for TetGen's orientation)."""
    P = nodes[tets]
    return np.einsum("ij,ij->i", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0])) / 6.0


def p1_laplacian(nodes: np.ndarray, tets: np.ndarray) -> sp.csr_matrix:
    """``(N, N)`` P1 stiffness matrix of the Laplacian, ``K_ij = ∫ ∇φ_i·∇φ_j``."""
    P = nodes[tets]
    J = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=1)  # (M, 3, 3) rows: edges
    inv = np.linalg.inv(J)  # columns: gradients of the barycentric coordinates 1..3
    grads = np.concatenate([-inv.sum(axis=2, keepdims=True), inv], axis=2).transpose(0, 2, 1)  # (M, 4, 3)
    volume = np.abs(np.linalg.det(J)) / 6.0
    local = volume[:, None, None] * np.einsum("mik,mjk->mij", grads, grads)
    rows = np.repeat(tets, 4, axis=1).reshape(-1)
    cols = np.tile(tets, (1, 4)).reshape(-1)
    N = len(nodes)
    return sp.coo_matrix((local.reshape(-1), (rows, cols)), shape=(N, N)).tocsr()


_VOLUME_MESHES: dict = {}


def volume_mesh(mesh: Mesh, max_tet_vertices: int = 20000) -> VolumeMesh:
    """The `VolumeMesh` of ``mesh`` (kept for the process, by the mesh's content)."""
    key = (mesh.content_hash, int(max_tet_vertices))
    if key not in _VOLUME_MESHES:
        if len(_VOLUME_MESHES) >= 4:
            _VOLUME_MESHES.pop(next(iter(_VOLUME_MESHES)))
        _VOLUME_MESHES[key] = _build_volume_mesh(mesh, int(max_tet_vertices))
    return _VOLUME_MESHES[key]


def _build_volume_mesh(mesh: Mesh, max_tet_vertices: int) -> VolumeMesh:
    solid = mesh if mesh.n_vertices <= max_tet_vertices else coarser(mesh, max_tet_vertices)
    tet = tet_mesh(solid.vertices, solid.faces)
    face = bary = None
    if solid is not mesh:
        face, bary = surface_interpolation(mesh.vertices, mesh.faces, solid.vertices)
    N = len(tet.nodes)
    lung = node_lungs(tet, mesh)  # the lungs are the connected pieces of the tet mesh
    vm = VolumeMesh(tet, lung, lung[tet.tets[:, 0]], np.abs(tet_volumes(tet.nodes, tet.tets)), face, bary)
    K = p1_laplacian(tet.nodes, tet.tets)
    n = tet.n_surface
    vm._interior = np.arange(n, N)
    vm._coupling = K[n:, :n]
    if N > n:
        vm._solve = spla.factorized(K[n:, n:].tocsc())
    return vm


def harmonic_extension(vm: VolumeMesh, boundary: np.ndarray) -> np.ndarray:
    """``(N, 3)``: the harmonic field in the tet mesh whose surface values are ``boundary``
    ``(n_surface, 3)`` (a discrete Laplace solve, one column at a time)."""
    boundary = np.asarray(boundary, dtype=float)
    out = np.zeros((vm.n_nodes, 3))
    out[: vm.tet.n_surface] = boundary
    if vm._solve is not None:
        rhs = -(vm._coupling @ boundary)
        for k in range(3):
            out[vm._interior, k] = vm._solve(rhs[:, k])
    return out


def volume_measures(vm: VolumeMesh, u_nodes: np.ndarray, up=UP, gravity=-UP) -> list[dict]:
    """One dict per lung with `VOLUME_QUANTITIES` from a displacement at the tet nodes."""
    up, down = _unit(up), _unit(gravity)
    nodes, tets = vm.tet.nodes, vm.tet.tets
    u_tet = u_nodes[tets].mean(axis=1)  # the P1 field's mean over each tetrahedron
    centre = nodes[tets].mean(axis=1)
    gained = tet_volumes(nodes + u_nodes, tets) * np.sign(tet_volumes(nodes, tets)) - vm.tet_volume
    out = []
    for c in np.unique(vm.tet_lung):
        lung = vm.tet_lung == c
        pts = nodes[vm.lung == c]
        h = _heights(centre, pts, up)
        below = _heights(centre, pts, -down)  # 0 = most dependent
        w = vm.tet_volume
        lower, upper = lung & (h <= 1 / 3), lung & (h >= 2 / 3)
        dep, nondep = lung & (below <= 1 / 3), lung & (below >= 2 / 3)
        cc = np.abs(u_tet @ up)
        lo, hi = _weighted(cc[lower], w[lower]), _weighted(cc[upper], w[upper])
        dv_dep = float(gained[dep].sum() / w[dep].sum())
        dv_non = float(gained[nondep].sum() / w[nondep].sum())
        out.append({
            "lower_third_cc_mm": lo,
            "upper_third_cc_mm": hi,
            "lower_upper_cc_ratio": lo / hi if hi > 0 else float("nan"),
            "mean_displacement_mm": _weighted(np.linalg.norm(u_tet[lung], axis=1), w[lung]),
            "dependent_volume_change": dv_dep,
            "nondependent_volume_change": dv_non,
            "dependent_ventilation_ratio": dv_dep / dv_non if abs(dv_non) > 1e-12 else float("nan"),
        })
    return out


def breathing_measures(mesh: Mesh, u: np.ndarray, gravity=-UP, up=UP, anterior=ANTERIOR,
                       max_tet_vertices: int = 20000, volume: bool = True) -> list[dict]:
    """One dict per lung with every quantity of `QUANTITIES` (``volume=False``: the
    surface ones only)."""
    lungs = surface_measures(mesh, u, up, anterior)
    if volume:
        vm = volume_mesh(mesh, max_tet_vertices)
        inside = harmonic_extension(vm, vm.boundary_values(mesh, u))
        for row, extra in zip(lungs, volume_measures(vm, inside, up, gravity)):
            row.update(extra)
    return lungs
