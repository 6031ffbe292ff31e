"""``fem`` — the linear-elastic reference (scikit-fem on a TetGen mesh of the lung).

The lung is a linear elastic solid (`lungbench.numerics.elasticity`): P1 (or P2) tetrahedra,
Young's modulus per tetrahedron from the scenario's compliance at its nodes,
``E = young_kpa · mean(S) / S`` (compliant tissue is soft; parenchyma is of the order of kPa),
Poisson ratio ``poisson``. Two loadings (``loading``):

* ``cavity`` — the primary reference: the lung follows its thoracic cavity
  (`lungbench.numerics.cavity`: the diaphragm descends as a piston, more on the dependent
  side lying down — ``diaphragm_profile``, ``dependent_gradient`` — the rib cage expands
  anteriorly and laterally, more at the lower ribs, the mediastinum stays) and slides
  along it without friction: ``u·n = u_cavity·n`` on the pleural surface, tangential motion free,
  the hilum held by the mediastinum — by default through a tether (tangential springs fading
  away from the hilum, ``tether`` sets their strength; ``tether = 0``: the hilum region held
  fixed, whose sharp edge folds the surface on fine meshes). The walls' shares of the volume
  change come from the posture (`lungbench.physiology.breathing_mechanics`, with
  sources), or the diaphragm's from ``diaphragm_share`` (0: a paralysed diaphragm, the rib cage
  does it all). Needs ``constraint = hilum``. With ``target_surface`` (a closed surface file,
  e.g. the measured end-inhale surface) the cavity's motion to the target's volume is then
  landed on that surface (`lungbench.numerics.target_surface`).
* ``traction`` — a uniform outward traction on the pleural surface (the transpulmonary
  pressure), with rigid motion removed by fixing the hilum (``constraint = hilum``) or by
  minimal constraints (``constraint = minimal``: no support reactions at all).

Each lung's side, axes and hilum come from `lungbench.geometry.anatomy.lung_anatomy`. The
problem is linear, so one solve gives the displacement per unit of the load; a frame scales it
with the shared exact cubic volume control. A surface of more than ``max_tet_vertices`` vertices is
solved on a coarser tet mesh of the same shape — the surface decimated by quadric error
(``fast-simplification``) to that many vertices — and the field is interpolated onto the
surface (barycentric on the nearest coarse triangle). Meshes above ``max_vertices`` are skipped
with the reason.

The linear solve (``linear_solver``): ``auto`` — SuperLU for small systems, pyamg's
smoothed-aggregation CG above; ``direct``; ``amg`` — the portable smoothed-aggregation CG of
`lungbench.numerics.amg` (hierarchy built on the host from the rigid-body modes, CG and
V-cycles on ``device``). ``device=cuda:N`` runs that AMG-CG on the GPU through CuPy; tet meshing
and assembly stay on the host. ``solver_s`` in the stats is the linear solve alone.

The material (``model``): ``linear`` — the above; ``neo-hookean`` — a compressible neo-Hookean
solid (total Lagrangian, the same E and ν) in the same sliding cavity, the contact a normal
constraint on the deformed configuration and each frame's volume met exactly by solving for the
load (`lungbench.numerics.neo_hookean_breath`); needs ``loading = cavity``.
"""
from __future__ import annotations

import logging
import time

import numpy as np
from scipy.spatial import cKDTree

from lungbench.geometry import decimation
from lungbench.geometry.anatomy import hilum_vertices, hilum_vertices_like, lung_anatomy
from lungbench.numerics.cavity import TETHER_STRENGTH, dome_warning, hilum_tether, thoracic_cavity
from lungbench.numerics.elasticity import LINEAR_SOLVERS, solve_sliding, solve_traction, tet_mesh
from lungbench.physiology.breathing_mechanics import DEPENDENT_DESCENT_GRADIENT, DIAPHRAGM_PROFILES, cavity_shares
from lungbench.core.errors import MeshError, UserError
from lungbench.geometry.surface import surface_interpolation
from lungbench.numerics.linear_motion import LinearMotion
from lungbench.numerics.target_surface import TargetCavity
from lungbench.numerics.tet_mesh import node_lungs
from lungbench.contract.backends import cupy_device_skip
from lungbench.contract.method import Method, warn_once
from lungbench.physiology.scenario import point_compliance
from lungbench.contract.registry import register
from lungbench.numerics.volume_control import VOLUME_CONTROLS

log = logging.getLogger(__name__)

UNIT_PRESSURE = 1e-4  # MPa (1 cmH₂O ≈ 0.98e-4 MPa); the frame's s scales it


@register
class Fem(Method):
    name = "fem"
    description = "linear-elastic reference: scikit-fem P1/P2 on a TetGen mesh, pleural traction or a sliding cavity"
    parameters = {
        "loading": ["traction", "cavity"],
        # linear elasticity, or large deformation (numerics.nonlinear_sliding; loading=cavity)
        "model": ["linear", "neo-hookean"],
        # loading=cavity: the diaphragm's share of the volume change; negative: the posture's
        # (lungbench.physiology.breathing_mechanics.DIAPHRAGM_SHARE); 0: a paralysed diaphragm
        "diaphragm_share": [-1.0],
        # loading=cavity: the diaphragm's descent, a piston (the whole base, more on the dependent
        # side) or the older dome; dependent_gradient < 0: breathing_mechanics' value
        "diaphragm_profile": list(DIAPHRAGM_PROFILES),
        "dependent_gradient": [-1.0],
        # loading=cavity: a closed surface file (the lung's measured end-inhale surface, in the
        # mesh's frame and units) to drive the lung onto, sliding, the hilum held; "": the cavity
        "target_surface": [""],
        # loading=cavity: the hilum's tether strength (numerics.cavity.hilum_tether); 0: a held patch
        "tether": [TETHER_STRENGTH],
        "order": [1, 2],
        "poisson": [0.4, 0.3, 0.45],
        "young_kpa": [3.0],
        "constraint": ["hilum", "minimal"],
        "max_vertices": [3_000_000],
        "max_tet_vertices": [20000],
        "volume_control": list(VOLUME_CONTROLS),
        # the elasticity solve (numerics.elasticity._solve_free): auto = SuperLU for small
        # systems, pyamg CG above; amg = the portable AMG-CG, its iterations on `device`
        "linear_solver": list(LINEAR_SOLVERS),
        "device": ["cpu", "cuda:0"],
    }

    free_parameters = ("target_surface",)

    def validate(self):
        p = self.params
        if p["order"] not in (1, 2):
            raise UserError(f"fem: order must be 1 or 2; got {p['order']}")
        if not 0.0 <= p["poisson"] < 0.5:
            raise UserError(f"fem: poisson must be in [0, 0.5); got {p['poisson']}")
        if not p["young_kpa"] > 0:
            raise UserError(f"fem: young_kpa must be > 0; got {p['young_kpa']}")
        if p["constraint"] == "minimal" and p["order"] != 1:
            raise UserError("fem: constraint=minimal is implemented for order=1")
        if not p["tether"] >= 0:
            raise UserError(f"fem: tether must be >= 0 (0: the hilum region held fixed); got {p['tether']}")
        if p["diaphragm_share"] > 1.0:
            raise UserError(f"fem: diaphragm_share must be in [0, 1] (negative: the posture's); got {p['diaphragm_share']}")
        if p["device"] != "cpu" and p["linear_solver"] == "direct":
            raise UserError(f"fem: linear_solver=direct runs on the host; use linear_solver=amg (or auto) with "
                            f"device={p['device']}")
        if p["target_surface"] and p["loading"] != "cavity":
            raise UserError("fem: target_surface drives the sliding cavity reference; use loading=cavity")
        if p["model"] != "linear" and p["loading"] != "cavity":
            raise UserError(f"fem: model={p['model']} is driven by the sliding cavity; use loading=cavity")
        if p["constraint"] == "minimal" and p["loading"] == "cavity":
            raise UserError("fem: loading=cavity holds the hilum (the lung could slide rigidly along its cavity "
                            "otherwise); use constraint=hilum")

    def skip(self, mesh, scenario):
        missing, reason = cupy_device_skip(self.name, self.params["device"])
        if missing:
            return True, reason
        if mesh.n_vertices > self.params["max_vertices"]:
            return True, (f"fem: {mesh.n_vertices} vertices is above max_vertices={self.params['max_vertices']} "
                          "(tet-meshing and solving that takes too long); raise max_vertices to run it")
        return False, ""

    def prepare(self, mesh, scenario):
        p = self.params
        t0 = time.perf_counter()
        solid = mesh if mesh.n_vertices <= p["max_tet_vertices"] else coarser(mesh, p["max_tet_vertices"])
        self.coarse = solid is not mesh
        self.tet = tet_mesh(solid.vertices, solid.faces)
        self.mesh_s = time.perf_counter() - t0
        nodes = self.tet.nodes
        label = node_lungs(self.tet, mesh)  # each node's lung
        S = np.empty(len(nodes))
        for c in range(mesh.n_components):
            S[label == c] = point_compliance(mesh, scenario, nodes[label == c], c)
        S_tet = S[self.tet.tets].mean(axis=1)
        young = p["young_kpa"] * 1e-3 * S_tet.mean() / S_tet  # MPa
        fixed = None
        if p["constraint"] == "hilum":  # traction keeps its hilum (a share of the solid's vertices)
            held = held_hilum(solid, mesh) if p["loading"] == "cavity" else hilum_vertices_like(solid, mesh)
            fixed = np.flatnonzero(held)
        self.hilum = fixed  # the solid's surface vertices (= tet nodes) of the hilum
        self.held = fixed  # those held fixed (loading=cavity with a tether: none)
        t0 = time.perf_counter()
        # on a GPU the linear solve is the device's AMG-CG (auto picks it there)
        solver = dict(linear_solver="amg" if p["device"] != "cpu" else p["linear_solver"], device=p["device"])
        self.warning = ""
        if p["loading"] == "cavity":
            share = p["diaphragm_share"] if p["diaphragm_share"] >= 0 else None
            self.shares = cavity_shares(scenario.posture, share)
            gradient = p["dependent_gradient"] if p["dependent_gradient"] >= 0 else DEPENDENT_DESCENT_GRADIENT
            self.cavity = thoracic_cavity(solid, lung_anatomy(mesh), self.shares, profile=p["diaphragm_profile"],
                                          gravity=scenario.gravity, gradient=gradient)
            self._log_target = (mesh, {}, [mesh.volume, 0.0])
            mu = float(np.mean(young)) / (2.0 * (1.0 + p["poisson"]))
            tether = hilum_tether(mesh, lung_anatomy(mesh), mu, p["tether"]) if p["tether"] > 0 else None
            self.held = None if tether is not None else fixed
            self.solution = solve_sliding(self.tet, young, p["poisson"], self.cavity, self.held, order=p["order"],
                                          tether=tether, **solver)
            if p["target_surface"]:  # the volume-driven motion to the target's volume, then landed on it
                self.target = load_target(p["target_surface"], mesh)
                prior = (self.target.volume - mesh.volume) / 1000.0 * self.solution.displacement
                self.cavity = TargetCavity(self.target.vertices, self.target.faces, (self.tet.nodes, prior))
                landing = solve_sliding(self.tet, young, p["poisson"], self.cavity, self.held, order=p["order"],
                                        tether=tether, **solver)
                landing.displacement = landing.displacement + prior
                self.solution = landing
        else:
            self.solution = solve_traction(self.tet, young, p["poisson"], UNIT_PRESSURE, fixed, order=p["order"],
                                           **solver)
        self.solve_s = time.perf_counter() - t0
        self.young = young
        surface = self.solution.displacement[: solid.n_vertices]
        if self.coarse:  # interpolate the coarse surface's field onto the input vertices
            face, bary = surface_interpolation(solid.vertices, solid.faces, mesh.vertices)
            surface = np.einsum("ik,ikj->ij", bary, surface[solid.faces[face]])
        self.motion = LinearMotion.for_mesh(mesh, surface, p["volume_control"], scenario)
        self.mesh_components, self.node_lung, self._last = mesh.components, label, None
        self.breath = None
        if p["model"] == "neo-hookean":
            from lungbench.numerics.neo_hookean_breath import NeoHookeanBreath

            self.breath = NeoHookeanBreath(mesh, solid, self.tet, young, p["poisson"], self.cavity, self.held, tether,
                                           p["order"], getattr(scenario, "lung_shares", ()), **solver)

    def frame(self, target_volume):
        if getattr(self, "breath", None) is not None:
            self._last = self.breath.frame(target_volume)
            return self._last
        if self.params["loading"] == "cavity" and not self.params["target_surface"]:
            self._note_breath(target_volume)
        self._last = self.motion.frame(target_volume)
        return self._last

    def interior_displacement(self):
        """The elastic solution on the tet nodes scaled to the last frame (each lung by its own
        scalar, read back from the surface: the surface motion is ``s·w``)."""
        last = getattr(self, "_last", None)
        if last is None:
            return None
        if getattr(self, "breath", None) is not None:
            return self.tet.nodes, self.tet.tets, self.breath.interior()
        rest, velocity = self.motion.rest, self.motion.velocity
        lung = self.mesh_components
        s = np.zeros(int(lung.max()) + 1)
        for c in range(len(s)):
            w = velocity[lung == c]
            s[c] = float(np.sum((last[lung == c] - rest[lung == c]) * w) / max(np.sum(w * w), 1e-300))
        return self.tet.nodes, self.tet.tets, s[self.node_lung][:, None] * self.solution.displacement

    def _note_breath(self, target_volume):
        """Keep each lung's largest |s| so far; warn (once) when the run's own breath pushes a
        diaphragm past a deep breath's excursion (`dome_warning`)."""
        m = self.motion
        s = m.lung_scalars(target_volume) if m.components is not None else np.array([m.control.solve(target_volume)])
        mesh, peaks, breath = self._log_target
        breath[1] = max(breath[1], abs(target_volume - breath[0]) / 1000.0)
        lungs = sorted(self.cavity.lungs)
        for k, c in enumerate(lungs):
            value = abs(float(s[k] if len(s) == len(lungs) else np.abs(s).max()))
            peaks[c] = max(peaks.get(c, 0.0), value)
        warning = dome_warning(self.cavity, peaks, breath[1])
        if warning and not self.warning:
            warn_once(log, "fem", mesh, warning)
        self.warning = warning or self.warning

    def stats(self):
        sol = self.solution
        out = {"n_tets": int(len(self.tet.tets)), "coarse_tet_mesh": self.coarse, "n_dofs": sol.n_dofs,
               "min_dihedral_deg": self.tet.min_dihedral_deg, "linear_solver": sol.solver,
               "solver_iterations": sol.iterations, "tet_mesh_s": self.mesh_s, "solve_s": self.solve_s,
               "solver_s": sol.linear_solve_s,
               # traction: per unit pressure (1e-4 MPa); cavity: per unit s of the cavity's motion
               "volume_per_unit_load_ml": self.motion.control.rate / 1000.0}
        if self.warning:
            out["warning"] = self.warning
        if self.params["target_surface"]:
            landed = self.motion.rest + self.motion.velocity
            out.update({"target_volume_ml": self.target.volume / 1000.0,
                        "target_miss_mm": float(self.cavity.miss(landed).mean())})
        if getattr(self, "breath", None) is not None:
            out.update(self.breath.stats())
        if self.params["loading"] == "cavity":
            out.update({"sliding_residual_mm": sol.constraint_residual, "diaphragm_share": self.shares.diaphragm,
                        "rib_cage_anterior_share": self.shares.anterior, "rib_cage_lateral_share": self.shares.lateral})
        return out

    def fields(self):
        return {"displacement_per_unit_load": np.linalg.norm(self.motion.velocity, axis=1)}

    def frame_update_for_counting(self):
        from lungbench.numerics.linear_motion import precombined_update

        m = self.motion
        return precombined_update, (m.rest, m.velocity, 0.5), len(m.rest)


def load_target(path: str, mesh):
    """The target surface file, read as ``mesh`` was (its units and patient frame), checked to
    have as many lungs."""
    from lungbench.geometry.loading import load_mesh

    target = load_mesh(path, units=getattr(mesh, "units", "mm"), orientation=getattr(mesh, "orientation", "RAS"))
    if target.n_components != mesh.n_components:
        raise UserError(f"fem: the target surface {path} has {target.n_components} lung(s), the mesh "
                        f"{mesh.n_components}; give the same lungs")
    return target


def held_hilum(solid, mesh) -> np.ndarray:
    """``(solid.n_vertices,)`` bool: the hilum of ``mesh`` (`lung_anatomy`) on ``solid``, the
    same lungs' surface or a coarser copy of it. On a copy, each lung's patch is the copy's
    vertices within the patch's radius on ``mesh`` (at least three): the same area however
    the copy's vertices are spread (decimation leaves flat regions such as the medial surface
    sparse, so a share of the vertices would cover more of it)."""
    if solid is mesh:
        return hilum_vertices(mesh)
    held = np.zeros(solid.n_vertices, dtype=bool)
    tree = cKDTree(solid.vertices)
    for lung in lung_anatomy(mesh):
        radius = np.linalg.norm(mesh.vertices[lung.hilum] - lung.hilum_center, axis=1).max()
        _, v = tree.query(lung.hilum_center)
        idx = np.flatnonzero(solid.components == solid.components[v])
        d = np.linalg.norm(solid.vertices[idx] - lung.hilum_center, axis=1)
        order = np.argsort(d, kind="stable")
        held[idx[order[: max(3, int(np.sum(d <= radius)))]]] = True
    return held


def coarser(mesh, n_vertices: int):
    """The same shape with about ``n_vertices`` vertices (`lungbench.geometry.decimation.coarser`)."""
    try:
        return decimation.coarser(mesh, n_vertices)
    except MeshError as exc:
        raise MeshError(f"fem: {exc}; raise max_tet_vertices") from None
