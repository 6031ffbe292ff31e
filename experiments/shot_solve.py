"""``shot_solve`` — the shot system solved by AMG-preconditioned CG across resolutions, at the
default fixed ρ and at the resolution-independent physical ρ (``rho_mode=physical``,
1 − ρ = (h/L)², L = 40 mm), beside plain CG on the same symmetrized system.

Every row is one solve to the shooting tolerance (max unshot / f ≤ ``tol``). The hierarchy
set-up (``setup_s``, once per mesh and ρ: it is reused across frames and scenarios) and the
solve (``seconds``) are timed apart. Each AMG row names its ``cycle``: ``K`` (the K-cycle, the
host's default) or ``V``, both from the same hierarchy (`lungbench.numerics.amg`). The CPU
part runs in ``make bench``; ``make bench-gpu`` runs the same ladder with the cycles on the device
(CuPy) next to Warp's CG and CuPy's CG, in the same run.
"""
from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from lungbench.harness.io.results import write_table
from lungbench.harness.report.study_text import Tables, render

ORDER = 25  # place in `make bench` (lower runs first)
NAME = "shot_solve"
TITLE = "The resolution-independent shot solve (AMG)"
reads: dict = {}  # the report reads no other study's tables
DEFAULTS = {
    "sizes": [255, 1000, 4000, 16000, 65000, 260000, 1000000],
    "rho": 0.9,  # southwell's default fixed ρ
    "diffusion_mm": 40.0,  # southwell's default diffusion length (rho_mode=physical)
    "tol": 1e-6,
    "cg_max_vertices": 260000,  # plain CG on the host above this is minutes at the physical ρ
    "gpu_sizes": [255, 4000, 65000, 1000000, 3000000],
    "gpu_cg_max_seconds": 5.0,
    "device": "cuda:0",
}


#: the device AMG's two forms of a cycle step (``kernels`` column): CuPy's sparse product and
#: array operations (the form of the first GPU run), or one fused CSR kernel (run after every
#: other row of the study, every size kept with its hierarchy for it, and only once the kernels
#: have passed a check in a separate process: a kernel fault poisons the process's CUDA context,
#: and would take every later row with it)
KERNELS = ("cupy", "fused")
#: the V-cycle with one iteration replayed as a CUDA graph (`lungbench.numerics.kernels.pcg_graph_cupy`),
#: after the fused rows and only once its own check has passed in a separate process: ``kernels``
#: ``graph`` (float64) or ``graph-mixed`` (float32 matrices in the V-cycle), ``per_graph``
#: iterations a replay, each followed by one read of the device's stopping flag; ``sweeps`` Jacobi
#: sweeps a side of each coarse correction (the hierarchy's 2, or 1: more iterations, fewer bytes each)
GRAPH_FORMS = (("graph", "float64", 1, 2), ("graph", "float64", 5, 2), ("graph-mixed", "mixed", 1, 2),
               ("graph-mixed", "mixed", 1, 1))


def steps(cfg: dict, gpu: bool = False) -> int:
    return len(cfg["gpu_sizes"] if gpu else cfg["sizes"])


@functools.lru_cache(maxsize=1)
def _mesh_and_strain(n: int):
    """The phantom of ``n`` vertices and its upright initial strain (both ρ of a size share them:
    at 3 M vertices the load, the adjacency and the fields take seconds)."""
    from lungbench.geometry.loading import load_mesh
    from lungbench.physiology import scenarios

    mesh = load_mesh(f"phantom:{n}")
    return mesh, scenarios.get("upright").fields(mesh).initial_strain


def _system(n: int, rho_kind: str, cfg: dict):
    from lungbench.numerics.shooting.system import physical_rho, symmetrized_system, transfer_matrix

    mesh, strain = _mesh_and_strain(n)
    rho = cfg["rho"] if rho_kind == "fixed" else physical_rho(mesh.mean_edge_length, cfg["diffusion_mm"])
    E = transfer_matrix(mesh.adjacency, strain, rho)
    K, t = symmetrized_system(E, strain, mesh.adjacency)
    return mesh, strain, rho, E, K, t


def _row(n, rho_kind, rho, device, solver, **values) -> dict:
    return {"n_vertices": n, "rho_mode": rho_kind, "rho": rho, "one_minus_rho": 1.0 - rho, "device": device,
            "solver": solver, **values}


def _cpu_rows(cfg: dict, n: int) -> list[dict]:
    from lungbench.numerics import amg, amg_shot
    from lungbench.numerics.shooting.solvers import solve_cg

    rows = []
    for rho_kind in ("fixed", "physical"):
        mesh, strain, rho, E, K, t = _system(n, rho_kind, cfg)
        t0 = time.perf_counter()
        hierarchy = amg.AmgHierarchy(K)
        setup = time.perf_counter() - t0
        for cycle in amg.CYCLES:
            r = amg_shot.pcg_shot(hierarchy, K, t, E, tol=cfg["tol"], cycle=cycle)
            rows.append(_row(n, rho_kind, rho, "host", "amg", cycle=cycle, status="ok", iterations=r.iterations,
                             setup_s=setup, seconds=r.seconds, residual=r.residual, levels=hierarchy.n_levels,
                             operator_complexity=hierarchy.operator_complexity))
        if n > cfg["cg_max_vertices"]:
            rows.append(_row(n, rho_kind, rho, "host", "cg", status="skipped",
                             reason=f"above cg_max_vertices={cfg['cg_max_vertices']}"))
            continue
        c = solve_cg(E, strain, mesh.adjacency, tol=cfg["tol"])
        rows.append(_row(n, rho_kind, rho, "host", "cg", status="ok", iterations=c.iterations, setup_s=0.0,
                         seconds=c.seconds, residual=c.residual))
    return rows


def _gpu_rows(cfg: dict, n: int, last_cg: dict, systems: dict) -> list[dict]:
    """The CG baselines and AMG-CG with CuPy's operations at ``n`` vertices, both ρ; each system
    and its hierarchy are kept in ``systems`` for `_fused_rows`."""
    from lungbench.numerics import amg, amg_shot
    from lungbench.numerics.kernels import southwell_warp

    device = cfg["device"]
    rows = []
    for rho_kind in ("fixed", "physical"):
        mesh, strain, rho, E, K, t = _system(n, rho_kind, cfg)
        for solver in ("warp_cg", "cupy_cg"):
            predicted = last_cg.get((solver, rho_kind), 0.0) * 4.0  # the next size is about 4x larger
            if predicted > cfg["gpu_cg_max_seconds"]:
                rows.append(_row(n, rho_kind, rho, device, solver, status="skipped",
                                 reason=f"predicted over gpu_cg_max_seconds={cfg['gpu_cg_max_seconds']}"))
                continue
            try:
                if solver == "warp_cg":
                    southwell_warp.warm_up(device)
                    c = southwell_warp.solve("cg", mesh.adjacency, strain, rho, "normalized", cfg["tol"], device)
                    iterations, seconds, residual = c.iterations, c.seconds, c.residual
                else:
                    iterations, seconds, residual = amg_shot.cupy_cg(K, t, E, cfg["tol"])
            except Exception as exc:  # noqa: BLE001 - a failing solve is a row, not a crash
                rows.append(_row(n, rho_kind, rho, device, solver, status="failed", reason=f"{type(exc).__name__}: {exc}"))
                continue
            last_cg[solver, rho_kind] = seconds
            every = southwell_warp.checked_every("cg", device) if solver == "warp_cg" else 1  # CuPy's: every one
            rows.append(_row(n, rho_kind, rho, device, solver, status="ok", iterations=iterations, setup_s=0.0,
                             seconds=seconds, residual=residual, checked_every=every))
        t0 = time.perf_counter()
        hierarchy = amg.AmgHierarchy(K, device=device, fused=False)  # the fused form runs last (_fused_rows)
        setup = time.perf_counter() - t0
        systems[n, rho_kind] = (rho, E, K, t, hierarchy, setup)
        rows += _amg_rows(cfg, n, rho_kind, systems[n, rho_kind], "cupy")
    return rows


def _amg_rows(cfg: dict, n: int, rho_kind: str, system: tuple, kernels: str) -> list[dict]:
    """AMG-CG with both cycles, in one device form (``kernels``), each failure a row."""
    from lungbench.numerics import amg, amg_shot

    rho, E, K, t, hierarchy, setup = system
    rows = []
    for cycle in amg.CYCLES:
        row = dict(cycle=cycle, kernels=kernels, setup_s=setup, levels=hierarchy.n_levels)
        try:
            form = hierarchy.with_fused(kernels == "fused")
            # K=None: the hierarchy's finest operator, which is K already on the device (no upload a call)
            amg_shot.pcg_shot(form, None, t, E, tol=cfg["tol"], cycle=cycle)  # warm-up: CuPy compiles on first use
            r = amg_shot.pcg_shot(form, None, t, E, tol=cfg["tol"], cycle=cycle)
        except Exception as exc:  # noqa: BLE001 - a failing solve is a row, not a crash
            rows.append(_row(n, rho_kind, rho, cfg["device"], "amg", status="failed",
                             reason=f"{type(exc).__name__}: {exc}", **row))
            continue
        rows.append(_row(n, rho_kind, rho, cfg["device"], "amg", status="ok", iterations=r.iterations,
                         seconds=r.seconds, residual=r.residual, **row))
    return rows


def _fused_rows(cfg: dict, systems: dict) -> list[dict]:
    """AMG-CG with the fused kernels, every size and ρ, after everything else of the study, and
    only once the kernels have passed their check in a separate process."""
    from lungbench.numerics import amg

    reason = _fused_check_failed()
    rows = []
    for (n, rho_kind), system in systems.items():
        if reason:
            rows += [_row(n, rho_kind, system[0], cfg["device"], "amg", cycle=cycle, kernels="fused", status="skipped",
                          reason=reason) for cycle in amg.CYCLES]
        else:
            rows += _amg_rows(cfg, n, rho_kind, system, "fused")
    return rows


def _graph_rows(cfg: dict, systems: dict, copy_bps: float) -> tuple[list[dict], dict]:
    """The V-cycle PCG replayed as a CUDA graph (`GRAPH_FORMS`), every size and ρ, with each
    iteration's bytes (`GraphedPcg.bytes_per_iteration`) against ``copy_bps``, a device copy's
    bandwidth measured in the same run; and the float64 iteration's bytes by (size, ρ), for the
    eager V-cycle's rows."""
    from lungbench.numerics import amg_shot
    from lungbench.numerics.kernels import csr_cupy, pcg_graph_cupy

    reason = _fused_check_failed() or csr_cupy.check_in_child(module=pcg_graph_cupy.__name__, what="the graphed PCG")
    rows, float64_bytes = [], {}
    for (n, rho_kind), system in systems.items():
        rho, E, K, t, hierarchy, setup = system
        for kernels, precision, per_graph, sweeps in GRAPH_FORMS:
            row = dict(cycle="V", kernels=kernels, per_graph=per_graph, sweeps=sweeps, setup_s=setup,
                       levels=hierarchy.n_levels)
            if reason:
                rows.append(_row(n, rho_kind, rho, cfg["device"], "amg", status="skipped", reason=reason, **row))
                continue
            try:
                solver = pcg_graph_cupy.GraphedPcg(hierarchy.with_fused(True), precision=precision, per_graph=per_graph,
                                                   sweeps=sweeps)
                amg_shot.pcg_shot_graphed(solver, t, E, tol=cfg["tol"])  # records the graph
                r = amg_shot.pcg_shot_graphed(solver, t, E, tol=cfg["tol"])
            except Exception as exc:  # noqa: BLE001 - a failing solve is a row, not a crash
                rows.append(_row(n, rho_kind, rho, cfg["device"], "amg", status="failed",
                                 reason=f"{type(exc).__name__}: {exc}", **row))
                continue
            bytes_ = solver.bytes_per_iteration()
            rows.append(_row(n, rho_kind, rho, cfg["device"], "amg", status="ok", iterations=r.iterations,
                             seconds=r.seconds, residual=r.residual, bytes_per_iteration=bytes_, copy_GBps=copy_bps / 1e9,
                             bandwidth_fraction=bytes_ * r.iterations / r.seconds / copy_bps, **row))
            if precision == "float64" and sweeps == hierarchy.sweeps:
                float64_bytes[n, rho_kind] = bytes_
            del solver
    return rows, float64_bytes


def _with_bandwidth(rows: list[dict], float64_bytes: dict, copy_bps: float) -> list[dict]:
    """The eager V-cycle rows with the float64 iteration's bytes and their share of the copy
    bandwidth (the same yardstick as the graph's rows)."""
    out = []
    for r in rows:
        key = (r["n_vertices"], r["rho_mode"])
        if r.get("cycle") == "V" and r.get("status") == "ok" and key in float64_bytes and "bytes_per_iteration" not in r:
            b = float64_bytes[key]
            r = {**r, "bytes_per_iteration": b, "copy_GBps": copy_bps / 1e9,
                 "bandwidth_fraction": b * r["iterations"] / r["seconds"] / copy_bps}
        out.append(r)
    return out


@functools.lru_cache(maxsize=1)
def _fused_check_failed() -> str | None:
    """Why the fused kernels are not run (their check in a separate process failed), or None:
    a kernel fault would end every later GPU measurement of this process."""
    from lungbench.numerics.kernels import csr_cupy

    return csr_cupy.check_in_child()


def run(cfg: dict, out: Path, progress=None, gpu: bool = False) -> None:
    rows, last_cg, systems = [], {}, {}
    name = "gpu.csv" if gpu else "ladder.csv"
    try:
        for n in cfg["gpu_sizes"] if gpu else cfg["sizes"]:
            rows += _gpu_rows(cfg, n, last_cg, systems) if gpu else _cpu_rows(cfg, n)
            write_table(out / name, rows)  # saved as the rows arrive
            if progress is not None:
                progress.update(1)
        if gpu:  # the fused kernels last: a fault of theirs can take no other row of the study with it
            rows += _fused_rows(cfg, systems)
            write_table(out / name, rows)
            from lungbench.numerics.kernels.pcg_graph_cupy import copy_bandwidth

            copy_bps = copy_bandwidth()
            graph_rows, float64_bytes = _graph_rows(cfg, systems, copy_bps)
            rows = _with_bandwidth(rows, float64_bytes, copy_bps) + graph_rows
            write_table(out / name, rows)
    finally:
        systems.clear()
        _mesh_and_strain.cache_clear()  # the largest mesh is not kept for the studies after this one


def _amg_form(df: pd.DataFrame) -> tuple[pd.Series, pd.Series]:
    """``(cycle, kernels)`` of every row: a table of an older run, without a ``cycle`` column, ran
    the V-cycle, and one without a ``kernels`` column predates the fused kernels (CuPy's)."""
    def column(name, old):
        return df[name].fillna(old).astype(str) if name in df.columns else pd.Series(old, index=df.index)

    return column("cycle", "V"), column("kernels", "cupy")


def _per_graph(df: pd.DataFrame) -> pd.Series:
    """Iterations a graph replay (1 for the rows of the eager forms, and of tables before it)."""
    if "per_graph" not in df.columns:
        return pd.Series(1, index=df.index)
    return pd.to_numeric(df.per_graph, errors="coerce").fillna(1).astype(int)


def solver_labels(df: pd.DataFrame, device: bool = False) -> pd.Series:
    """``amg-K`` / ``amg-V`` for the AMG rows, the solver's name for the others. On a ``device``
    table the AMG rows whose steps were CuPy's operations, not the fused kernels, say so."""
    cycle, kernels = _amg_form(df)
    labels = "amg-" + cycle
    if device:
        labels = labels.where(kernels != "cupy", labels + " (CuPy ops)")
        labels = labels.where(kernels != "graph", labels + " (graph)")
        labels = labels.where(kernels != "graph-mixed", labels + " (graph, mixed)")
        per_graph = _per_graph(df)
        labels = labels.where(per_graph <= 1, labels.str.replace(")", "", regex=False)
                              + ", " + per_graph.astype(str) + " a replay)")
        if "sweeps" in df.columns:
            one = pd.to_numeric(df.sweeps, errors="coerce") == 1
            labels = labels.where(~one, labels.str.replace(")", "", regex=False) + ", 1 sweep)")
    return df.solver.where(df.solver != "amg", labels)


def _plot(df: pd.DataFrame, figures: Path, name: str, title: str, device: bool = False) -> None:
    import matplotlib.pyplot as plt

    from lungbench.harness.io.figures import save

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    ok = df[df.status == "ok"].assign(solver=solver_labels(df, device))
    for (solver, rho_kind), g in ok.groupby(["solver", "rho_mode"]):
        g = g.sort_values("n_vertices")
        style = "-" if rho_kind == "physical" else "--"
        axes[0].plot(g.n_vertices, g.iterations, style, marker="o", label=f"{solver}, {rho_kind} ρ")
        axes[1].plot(g.n_vertices, g.seconds, style, marker="o", label=f"{solver}, {rho_kind} ρ")
    for ax, label in zip(axes, ("iterations to tol", "solve time (s)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("vertices")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    save(fig, figures / name)


def _table(df: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in ("n_vertices", "rho_mode", "one_minus_rho", "solver", "cycle", "kernels", "per_graph", "sweeps", "status",
                        "iterations", "setup_s", "seconds", "residual", "levels", "bytes_per_iteration",
                        "bandwidth_fraction") if c in df.columns]
    return df[cols]


CPU_TITLE = "shot solve on the host: AMG-CG (K- and V-cycle) against CG (same system, same tol)"


def gpu_title(card: str) -> str:
    return f"shot solve on {card}: AMG-CG (cycles on the device), Warp CG, CuPy CG"


def facts(tables) -> dict:
    """Per AMG cycle, its rows at the physical ρ and at the fixed ρ from 1 000 vertices; plain
    CG's at the physical ρ; the table."""
    df = tables["ladder.csv"]
    labels = solver_labels(df)
    ok = df.status == "ok"
    amg = []
    for label, name in (("amg-K", "the K-cycle"), ("amg-V", "the V-cycle")):
        phys = df[(labels == label) & ok & (df.rho_mode == "physical")].sort_values("n_vertices")
        if len(phys):
            amg.append((name, phys, df[(labels == label) & ok & (df.rho_mode == "fixed") & (df.n_vertices >= 1000)]))
    return {"amg": amg, "cg": df[(df.solver == "cg") & ok & (df.rho_mode == "physical")].sort_values("n_vertices"),
            "table": _table(df)}


#: the device forms in the report's order: the graphs first (mixed precision, then float64), then
#: the eager fused kernels, then CuPy's operations
FORM_RANK = {"graph-mixed": 0, "graph": 1, "fused": 2, "cupy": 3}


def gpu_facts(tables) -> dict:
    """At the largest size, for each ρ: every AMG row (in `FORM_RANK`'s order; the V-cycle first
    in each) with the CG rows of the same size and ρ beside it; and the copy bandwidth measured."""
    df = tables["gpu.csv"]
    cycle, kernels = _amg_form(df)
    ok = df.assign(cycle=cycle, kernels=kernels)[df.status == "ok"]
    big = ok[ok.n_vertices == ok.n_vertices.max()]
    lines = []
    for rho_kind in ("fixed", "physical"):
        rows = big[big.rho_mode == rho_kind]
        g = rows[rows.solver != "amg"].set_index("solver")
        amg_rows = rows[rows.solver == "amg"]
        form_rank = amg_rows.kernels.map(FORM_RANK).fillna(len(FORM_RANK)).values
        amg_rows = amg_rows.iloc[np.lexsort((_per_graph(amg_rows).values, (amg_rows.cycle != "V").values, form_rank))]
        for a in amg_rows.itertuples():
            lines.append({"rho_kind": rho_kind, "one_minus_rho": rows.one_minus_rho.iloc[0], "amg": a,
                          "others": [(o.replace("_", " "), g.loc[o, "seconds"]) for o in ("warp_cg", "cupy_cg")
                                     if o in g.index]})
    copy = df.copy_GBps.dropna() if "copy_GBps" in df.columns else pd.Series(dtype=float)
    return {"n": int(big.n_vertices.max()) if len(big) else 0, "lines": lines, "table": _table(df),
            "copy_GBps": float(copy.iloc[0]) if len(copy) else None}


def report(folder: Path, figures: Path) -> str:
    tables = Tables(folder, reads)
    _plot(tables["ladder.csv"], figures, "shot_solve_cpu.png", CPU_TITLE)
    return render(sys.modules[__name__], NAME, f=facts(tables), title=CPU_TITLE)


def report_gpu(folder: Path, figures: Path, card: str) -> str:
    tables = Tables(folder, reads, bench=Path(folder).parent.parent)
    if not tables.has("gpu.csv"):
        return "No GPU rows."
    _plot(tables["gpu.csv"], figures, "shot_solve_gpu.png", gpu_title(card), device=True)
    return render(sys.modules[__name__], "shot_solve_gpu", f=gpu_facts(tables), title=gpu_title(card), card=card)
