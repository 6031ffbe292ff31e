"""AMG-preconditioned CG on the shot system ``(I - Eᵀ)·shot = f`` through its symmetrized form
``(K, t)`` (`lungbench.numerics.shooting.system.symmetrized_system`), with the hierarchy and
cycles of `lungbench.numerics.amg`: the ``amg`` solver of the Southwell method.

* The shot's hierarchy is reused across frames (the shot is solved once per prepare) and
  across scenarios of the same mesh: a hierarchy built for one strain field still
  preconditions the K of another (a nearby SPD operator) — CG stays exact, only the
  iteration count may change.
* The stopping test is the shooting residual every other solver uses, ``max unshot / f ≤ tol``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from lungbench.core.errors import NumericalFailure
from lungbench.numerics.amg import AmgHierarchy, default_cycle, pcg_loop, synchronize


@dataclass
class AmgSolve:
    shot: np.ndarray
    iterations: int
    residual: float  # max unshot / f
    seconds: float  # the PCG iterations on the device (hierarchy built before the timer)


def pcg_shot(hierarchy: AmgHierarchy, K, t: np.ndarray, E: sp.csr_matrix, force: float = 1.0,
             tol: float = 1e-6, max_iterations: int = 500, cycle: str | None = None) -> AmgSolve:
    """Preconditioned CG on ``K x = f/t`` (``shot = t·x``), stopping on the shooting residual
    ``max|f + Eᵀ shot − shot| / f ≤ tol``, evaluated on the device each iteration as
    ``max|t · (f/t − K x)| / f`` (the same quantity, since ``I − Eᵀ = T K T⁻¹``). ``cycle``:
    ``K`` or ``V`` (None: `default_cycle` of the hierarchy's device). ``K`` None: the
    hierarchy's finest operator, already on its device (the hierarchy was built from this K)."""
    xp = hierarchy.xp
    cycle = cycle or default_cycle(hierarchy.device)
    Kd = hierarchy.levels[0].A if K is None else hierarchy.put(K)
    td = xp.asarray(t)
    b = xp.asarray(np.full(len(t), float(force)) / t)
    limit = 0.5 * tol * force  # margin for the drift of the recursive residual
    synchronize(xp)
    t0 = time.perf_counter()
    x, iterations = pcg_loop(hierarchy, Kd, b, lambda r: float(xp.abs(td * r).max()) <= limit, max_iterations, cycle)
    synchronize(xp)
    seconds = time.perf_counter() - t0
    return _checked(t * (x if xp is np else xp.asnumpy(x)), E, force, tol, iterations, seconds)


def pcg_shot_graphed(solver, t: np.ndarray, E: sp.csr_matrix, force: float = 1.0, tol: float = 1e-6,
                     max_iterations: int = 500) -> AmgSolve:
    """`pcg_shot` with the V-cycle, an iteration replayed as a CUDA graph
    (`lungbench.numerics.kernels.pcg_graph_cupy.GraphedPcg` ``solver``, built on the hierarchy
    whose finest operator is this K): the same stopping test, evaluated on the device and read
    once a replay; the same check of the shooting residual on the host in float64."""
    import cupy as cp

    td = cp.asarray(t)
    b = cp.asarray(np.full(len(t), float(force)) / t)
    synchronize(cp)
    t0 = time.perf_counter()
    solve = solver.solve(b, 0.5 * tol * force, max_iterations, scale=td)
    synchronize(cp)
    seconds = time.perf_counter() - t0
    return _checked(t * cp.asnumpy(solve.x), E, force, tol, solve.iterations, seconds)


def _checked(shot: np.ndarray, E: sp.csr_matrix, force: float, tol: float, iterations: int, seconds: float) -> AmgSolve:
    """The solve, once its shooting residual ``max|f + Eᵀ shot − shot| / f`` (float64, on the
    host) is at most ``tol``."""
    true_residual = float(np.abs(force + E.T @ shot - shot).max() / force)
    if true_residual > tol:
        raise NumericalFailure(f"AMG-CG did not reach tol={tol} in {iterations} iterations (residual {true_residual:.2e})")
    return AmgSolve(shot, iterations, true_residual, seconds)


#: hierarchies by (adjacency content, ρ, device): reused across frames and scenarios of a mesh
_HIERARCHIES: dict[tuple, AmgHierarchy] = {}
_MAX_CACHED = 4


def _pattern_key(adjacency: sp.csr_matrix, rho: float, device: str) -> tuple:
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(adjacency.indptr).tobytes())
    h.update(np.ascontiguousarray(adjacency.indices).tobytes())
    return (h.hexdigest(), float(np.round(rho, 14)), device)


def hierarchy_for(K: sp.csr_matrix, adjacency: sp.csr_matrix, rho: float, device: str = "cpu") -> tuple[AmgHierarchy, bool]:
    """The cached hierarchy of this mesh and ρ on ``device`` (built from ``K`` if none yet);
    ``(hierarchy, reused)``."""
    key = _pattern_key(adjacency, rho, device)
    if key in _HIERARCHIES:
        return _HIERARCHIES[key], True
    while len(_HIERARCHIES) >= _MAX_CACHED:
        _HIERARCHIES.pop(next(iter(_HIERARCHIES)))
    _HIERARCHIES[key] = AmgHierarchy(K, device=device)
    return _HIERARCHIES[key], False


def solve_amg(K: sp.csr_matrix, t: np.ndarray, E: sp.csr_matrix, adjacency: sp.csr_matrix, rho: float,
              force: float = 1.0, tol: float = 1e-8, device: str = "cpu") -> tuple[AmgSolve, int]:
    """The shot field by AMG-preconditioned CG on the symmetrized system ``(K, t)`` of ``E``
    (`lungbench.numerics.shooting.system.symmetrized_system`), with the mesh's cached hierarchy;
    ``(solve, work)``, work in matrix entries visited. ``seconds`` is the PCG solve (the
    hierarchy set-up, done once per mesh and ρ, is ``setup_s`` of the hierarchy)."""
    hierarchy, _ = hierarchy_for(K, adjacency, rho, device)
    cycle = default_cycle(device)
    result = pcg_shot(hierarchy, K, t, E, force=force, tol=tol, cycle=cycle)
    return result, int(result.iterations * hierarchy.work_per_iteration(cycle))


def cupy_cg(K, t, E, tol: float) -> tuple[int, float, float]:
    """CuPy's CG on the symmetrized system, tightened (like the host CG) until the shooting
    residual max|f + Eᵀ shot − shot| / f is below ``tol``; iterations and seconds summed over
    the tightenings."""
    import inspect

    import cupy as cp
    import cupyx.scipy.sparse as csp
    import cupyx.scipy.sparse.linalg as cspla

    keyword = "rtol" if "rtol" in inspect.signature(cspla.cg).parameters else "tol"
    Kd, b = csp.csr_matrix(K), cp.asarray(np.ones(len(t)) / t)
    cspla.cg(Kd, b, maxiter=5, **{keyword: 1e-3})  # warm-up: compile CuPy's kernels
    x, count, seconds, relative, residual = cp.zeros_like(b), [0], 0.0, tol, np.inf
    for _ in range(6):
        cp.cuda.Device().synchronize()
        t0 = time.perf_counter()
        x, _ = cspla.cg(Kd, b, x0=x, atol=0.0, maxiter=200_000, callback=lambda xk: count.__setitem__(0, count[0] + 1),
                        **{keyword: relative})
        cp.cuda.Device().synchronize()
        seconds += time.perf_counter() - t0
        shot = t * cp.asnumpy(x)
        residual = float(np.abs(1.0 + E.T @ shot - shot).max())
        if residual <= tol:
            break
        relative /= 10.0
    return count[0], seconds, residual
