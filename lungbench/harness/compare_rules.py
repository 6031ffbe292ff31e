"""What ``lungbench compare`` lets differ between two CPUs, by column name, declared in one place.

Two runs of the same code on two CPUs round differently (vector widths, FMA, BLAS kernels), and
an iterative solver stops on a test of its last digits, so some numbers legitimately move. They
are judged by these rules instead of the general tolerance (`lungbench.harness.compare`):

* **Iteration counts** of iterative solvers (`is_iteration_count`: a column named
  ``iterations`` or ending in ``_iterations``, ``_sweeps``; the counts of shots and the
  solver's ``work`` that follow them) agree within ``ITERATION_BAND`` of the old count, plus
  ``ITERATION_SLACK`` iterations: a converged solve stops a few iterations earlier or later as
  its residual crosses the tolerance in another rounding; a count that moves by more is a
  change of the solver. ``param_*`` columns are parameters, not counts: they must be equal.
* **Numbers a solver drives below its tolerance** (`is_below_tolerance`: a column named
  ``residual`` or ending in ``_residual``, and ``rel_error_vs_direct``): two values that are both
  at or below the row's solver tolerance are equal for a regression, whatever their digits (the
  solver was asked for no more). One above it, or both above it, is judged as any number.
* **The solver tolerance of a row** (`solver_tolerance`): the row's own ``tol`` or
  ``param_tol`` column; else the study config key that the table's solves use
  (`TABLE_TOLERANCES`), read from the shipped config (its smoke version for a smoke
  folder). With neither, the residual is judged as any number.

* **Timings** are ratios, listed beyond `FACTOR` (the noise measured between two idle runs on the
  CI machine), not judged under `MIN_SECONDS` in both folders, and not compared at all in tables
  timed beside other workers (`CONCURRENTLY_TIMED`).

These rules never loosen any other column.
"""
from __future__ import annotations

import functools
import math
import re

#: a timing under this in both folders is not judged: one run of a solve or a prepare of a few
#: milliseconds varies by several times between two idle runs on the same 2-core VM (measured
#: 1.5 -> 6.7 ms for one solve: scheduler and cache noise, not a change in the code)
MIN_SECONDS = 0.02

#: a timing is listed (and, on the same machine, judged) beyond this ratio new/old either way:
#: two idle runs of the same commit on the same 2-core VM differed by up to x1.66 on one run's
#: prepare or frames (fem's prepare at 255 vertices 45 -> 75 ms, a mass_spring prepare 0.35 ->
#: 0.57 s; `make bench` at e58fdb3 against the reference made at b4907e8)
FACTOR = 2.0
#: tables whose times are each run's own but measured while another worker process ran another
#: run (the study's steps run side by side: `lungbench.harness.run.step_pool`): their timings are
#: not compared (read times from `scaling`, which runs one run at a time)
CONCURRENTLY_TIMED = ("accuracy/",)

#: an iteration count agrees within this fraction of the old count (plus ITERATION_SLACK)
ITERATION_BAND = 0.25
#: ... and this many iterations (small counts: 3 -> 5 is rounding, not a slower solver)
ITERATION_SLACK = 2
_ITERATIONS = re.compile(r"(^|_)(iterations|sweeps|shots|work|work_per_vertex)$")
_BELOW_TOLERANCE = re.compile(r"((^|_)residual|^rel_error_vs_direct)$")
#: a row's own solver tolerance, first found
ROW_TOLERANCE_COLUMNS = ("tol", "param_tol")
#: tables whose rows do not carry their tolerance: (study, config key) of the tolerance their
#: solves ran to. A table path is the one under its results folder (``gpu/`` left off).
TABLE_TOLERANCES = {
    "convergence/solvers.csv": ("convergence", "solver_tol"),
    "convergence/history.csv": ("convergence", "solver_tol"),
    "convergence/rho_sweep.csv": ("convergence", "rho_sweep_tol"),
    "shot_solve/ladder.csv": ("shot_solve", "tol"),
    "shot_solve/gpu.csv": ("shot_solve", "tol"),
    "scaling/solve.csv": ("scaling", "solve_tol"),
}


def timed_concurrently(table: str) -> bool:
    """Whether ``table``'s times were measured beside other workers (`CONCURRENTLY_TIMED`)."""
    parts = table.split("/")
    rel = "/".join(parts[1:] if parts[0] == "gpu" else parts)
    return rel.startswith(CONCURRENTLY_TIMED)


def is_iteration_count(column: str) -> bool:
    """A count of an iterative solver's iterations (or of the work they do)."""
    return not column.startswith("param_") and bool(_ITERATIONS.search(column))


def is_below_tolerance(column: str) -> bool:
    """A number the solver drives below its tolerance (a residual, the error it leaves)."""
    return not column.startswith("param_") and bool(_BELOW_TOLERANCE.search(column))


def iterations_agree(old: float, new: float) -> bool:
    """``|new − old| ≤ ITERATION_BAND·|old| + ITERATION_SLACK``."""
    return abs(new - old) <= ITERATION_BAND * abs(old) + ITERATION_SLACK


def both_below(old: float, new: float, tol: float | None) -> bool:
    """Both values at or below the solver tolerance ``tol`` (False when ``tol`` is unknown)."""
    return tol is not None and abs(old) <= tol and abs(new) <= tol


def solver_tolerance(table: str, row, smoke: bool = False) -> float | None:
    """The tolerance the row's solve ran to: its own column, else its table's study config
    (`TABLE_TOLERANCES`); None when neither says."""
    for column in ROW_TOLERANCE_COLUMNS:
        value = _positive(row.get(column))
        if value is not None:
            return value
    parts = table.split("/")
    if parts[0] == "gpu":
        parts = parts[1:]
    where = TABLE_TOLERANCES.get("/".join(parts))
    return None if where is None else _config_value(*where, smoke)


def _positive(value) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if x > 0 and math.isfinite(x) else None


@functools.lru_cache(maxsize=None)
def _config_value(study: str, key: str, smoke: bool) -> float | None:
    """``key`` of the shipped config of ``study``; None when it cannot be read here."""
    from lungbench.harness.run.studies import load_config

    try:
        return _positive(load_config(study, smoke).get(key))
    except Exception:  # noqa: BLE001 - a study that cannot load leaves its residuals judged as numbers
        return None
