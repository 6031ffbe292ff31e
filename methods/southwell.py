"""``southwell`` — the paper's strain net: shooting (Southwell relaxation) for the magnitude,
a neighbour-weighted direction, and scaling along it.

1. initial strain S from the scenario (Table 3 curve; pathology applied) — the *compliance*;
2. the shot field: ``(I - Eᵀ)·shot = f`` solved by shooting (:mod:`lungbench.shooting`);
3. the direction per vertex (:mod:`lungbench.directions`);
4. positions ``x_i(s) = x_i⁰ + s·shot_i·n_i`` with s from the volume control
   (:mod:`lungbench.volume_control`): ``exact`` solves the cubic volume, ``sav`` takes the
   paper's incremental surface-area-for-volume steps.

Parameters (first value is the default): ``transfer`` (normalized | literal), ``rho`` (the part
of a force handed on), ``rho_mode`` (fixed: rho as given — the paper; physical:
``1 - ρ = (h/L)²`` with h the mean edge length and ``diffusion_mm`` = L, so the field does not
depend on resolution), ``solver``, ``tol`` (max unshot / f at the end), ``direction``,
``volume_control``.
"""
from __future__ import annotations

import numpy as np

from lungbench import directions as dirs
from lungbench import shooting
from lungbench.errors import UserError
from lungbench.linear_motion import LinearMotion, precombined_update
from lungbench.method import Method
from lungbench.registry import register
from lungbench.volume_control import VOLUME_CONTROLS


def paper_update(rest, shot, direction, s):
    """The paper's per-vertex scaling as written: ``rest + (shot·s)·normal``."""
    return rest + (shot * s)[:, None] * direction


@register
class Southwell(Method):
    name = "southwell"
    description = "the paper's strain net: Southwell shooting, neighbour-weighted directions, scaling"
    parameters = {
        "transfer": list(shooting.TRANSFERS),
        "rho": [0.9],
        "rho_mode": list(shooting.RHO_MODES),
        "diffusion_mm": [40.0],
        "solver": list(shooting.SOLVERS),
        "tol": [1e-6],
        "direction": list(dirs.DIRECTIONS),
        "volume_control": list(VOLUME_CONTROLS),
    }

    def validate(self):
        p = self.params
        limit = 1.0 if p["transfer"] == "literal" else 1.0 - 1e-15
        if not 0.0 < p["rho"] <= limit:
            raise UserError(
                f"southwell: rho={p['rho']} is out of range; use 0 < rho < 1 (the part of a force handed on)"
            )
        if not p["tol"] > 0:
            raise UserError(f"southwell: tol must be > 0; got {p['tol']}")
        if not p["diffusion_mm"] > 0:
            raise UserError(f"southwell: diffusion_mm must be > 0; got {p['diffusion_mm']}")
        if p["solver"] == "cg" and p["transfer"] == "literal":
            raise UserError("southwell: solver=cg needs transfer=normalized (a symmetrizable system)")

    def compile(self):
        if self.params["solver"] == "sequential":
            from lungbench.kernels import southwell_sequential

            southwell_sequential.load()

    def prepare(self, mesh, scenario):
        p = self.params
        fields = scenario.fields(mesh)
        strain = fields.compliance
        rho = p["rho"]
        if p["rho_mode"] == "physical":
            rho = shooting.physical_rho(mesh.mean_edge_length, p["diffusion_mm"])
        E = shooting.transfer_matrix(mesh.adjacency, strain, rho, p["transfer"])
        self._spectral_bound = shooting.check_convergent(E, p["transfer"], rho)
        result = shooting.solve(p["solver"], E, strain, mesh.adjacency, tol=p["tol"], reading=p["transfer"])
        self.rho = rho
        self.result = result
        self.shot = result.shot / result.shot.mean()  # the scale is absorbed by s
        self.direction = dirs.directions(p["direction"], mesh, self.shot)
        self.motion = LinearMotion(mesh.vertices, self.shot[:, None] * self.direction, mesh.faces, p["volume_control"])
        self._strain = strain

    def frame(self, target_volume):
        return self.motion.frame(target_volume)

    def stats(self):
        r = self.result
        return {
            "rho": self.rho,
            "spectral_radius_bound": self._spectral_bound,
            "solver_iterations": r.iterations,
            "solver_work": r.work,
            "solver_residual": r.residual,
            "solver_s": r.seconds,
        }

    def fields(self):
        return {"shot": self.shot, "compliance": self._strain}

    def frame_update_for_counting(self):
        m = self.motion
        return precombined_update, (m.rest, m.velocity, 0.5), len(m.rest)

    def paper_update_for_counting(self):
        """The update as the paper writes it (shot, scalar and normal separate)."""
        return paper_update, (self.motion.rest, self.shot, self.direction, 0.5), len(self.shot)
