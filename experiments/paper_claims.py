"""``paper_claims`` — the paper's claims, one by one: the Table 3 strain curve, the counted
operations per vertex ("3 vs 81"), real-time frame rates on the 255-vertex and the largest
affordable phantom, pictures of the rest and inhaled lung (cf. its figures 6–8), and the
stiffness claim (from the ``stiffness`` experiment's rows)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from lungbench import registry, scenarios
from lungbench.geometry import signed_volume
from lungbench.loading import load_mesh
from lungbench.opcount import count_ops
from lungbench.physiology import TABLE3, strain_curve
from lungbench.results import read_table, write_table
from lungbench.schedules import ML, Schedule
from lungbench.sysinfo import metadata
from lungbench.timing import copy_baseline, time_calls

NAME = "paper_claims"
TITLE = "Paper claims"
DEFAULTS = {
    "frame_rate_sizes": [255, 1_000_000, 3_000_000],
    "frame_rate_solver": "cg",  # the shot field's solver for the frame-rate meshes (not timed)
    "picture_mesh": "phantom:4000",
    "picture_inhale_ml": 1000.0,
    "repeats": 50,
}


def _southwell(mesh, solver="sequential", **params):
    m = registry.create("southwell", solver=solver, **params)
    m.compile()
    m.prepare(mesh, scenarios.get("upright"))
    return m


def run(cfg: dict, out: Path, progress=None) -> None:
    r = np.linspace(0.0, 1.0, 201)
    write_table(out / "table3_curve.csv", pd.DataFrame({"r": r, "initial_strain": strain_curve(r)}))
    write_table(out / "table3_points.csv", [
        {"r": p, "paper_strain": s, "lungbench_strain": float(strain_curve(p))} for p, s in TABLE3])

    mesh = load_mesh("phantom:255")
    method = _southwell(mesh)
    ops = []
    for form, (fn, args, n) in {
        "paper form: x0 + (shot*s)*n": method.paper_update_for_counting(),
        "precombined: x0 + s*w": method.frame_update_for_counting(),
    }.items():
        c = count_ops(fn, args, n)
        ops.append({"method": "southwell", "form": form, "flops_per_vertex": c["flops_per_vertex"],
                    "vector_ops_per_vertex": c["vector_ops_per_vertex"]})
    spring = registry.create("mass_spring")
    spring.prepare(mesh, scenarios.get("upright"))
    c = count_ops(*spring.frame_update_for_counting())
    ops.append({"method": "mass_spring", "form": "one explicit substep (springs, pressure, integration)",
                "flops_per_vertex": c["flops_per_vertex"], "vector_ops_per_vertex": c["vector_ops_per_vertex"]})
    ops.append({"method": "mass_spring", "form": f"one frame: {spring.substeps} substeps at the stable dt (255 vertices)",
                "flops_per_vertex": c["flops_per_vertex"] * spring.substeps,
                "vector_ops_per_vertex": c["vector_ops_per_vertex"] * spring.substeps})
    write_table(out / "ops.csv", ops)
    if progress is not None:
        progress.update(1)

    rates = []
    for n in cfg["frame_rate_sizes"]:
        mesh = load_mesh(f"phantom:{n}")
        method = _southwell(mesh, solver="sequential" if n <= 20_000 else cfg["frame_rate_solver"])
        targets = Schedule("sine").targets(mesh.volume)[1:]
        it = iter(np.tile(targets, 10_000))
        frame_s = time_calls(lambda: method.frame(float(next(it))), repeats=cfg["repeats"])
        moved = 3 * 3 * 8 * n  # read rest + velocity, write positions: 72 bytes a vertex
        copy_s = copy_baseline(moved, repeats=cfg["repeats"])
        rates.append({"n_vertices": n, "backend": "numpy", "device": metadata()["cpu"],
                      "frame_median_s": float(np.median(frame_s)), "frame_p95_s": float(np.percentile(frame_s, 95)),
                      "fps": 1.0 / float(np.median(frame_s)), "copy_same_bytes_s": float(np.median(copy_s)),
                      "ratio_to_copy": float(np.median(frame_s) / np.median(copy_s)),
                      "bytes_per_frame": moved})
        if progress is not None:
            progress.update(1)
    write_table(out / "frame_rates.csv", rates)

    mesh = load_mesh(cfg["picture_mesh"])
    method = _southwell(mesh)
    inhaled = method.frame(mesh.volume + cfg["picture_inhale_ml"] * ML).copy()
    np.savez_compressed(out / "picture.npz", rest=mesh.vertices, inhaled=inhaled, faces=mesh.faces,
                        volume_rest=mesh.volume, volume_inhaled=signed_volume(inhaled, mesh.faces))
    if progress is not None:
        progress.update(1)


def steps(cfg: dict) -> int:
    return 2 + len(cfg["frame_rate_sizes"])


def report(folder: Path, figures: Path) -> str:
    import matplotlib.pyplot as plt

    from lungbench.plotting import draw_surface, save

    pts = read_table(folder / "table3_points.csv")
    curve = read_table(folder / "table3_curve.csv")
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(curve.r, curve.initial_strain, label="lungbench curve (exp. then Gaussian)")
    ax.plot(pts.r, pts.paper_strain, "o", label="paper, Table 3")
    ax.set_xlabel("distance ratio r from the most compliant region")
    ax.set_ylabel("initial strain S")
    ax.legend()
    ax.set_title("Initial strain assignment (paper §5.2, Table 3)")
    save(fig, figures / "table3_curve.png")

    pic = np.load(folder / "picture.npz")
    u = np.linalg.norm(pic["inhaled"] - pic["rest"], axis=1)
    fig = plt.figure(figsize=(9, 4.5))
    limits = (np.minimum(pic["rest"].min(0), pic["inhaled"].min(0)), np.maximum(pic["rest"].max(0), pic["inhaled"].max(0)))
    for k, (key, title) in enumerate([("rest", "rest (end-expiration)"), ("inhaled", "inhaled")]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        values = np.zeros_like(u) if key == "rest" else u
        draw_surface(ax, pic[key], pic["faces"], values, 0.0, u.max(), cmap="YlOrRd", limits=limits)
        ax.set_title(f"{title}: {float(pic['volume_' + key]) / ML:.0f} mL")
    save(fig, figures / "rest_inhaled.png")

    ops = read_table(folder / "ops.csv")
    rates = read_table(folder / "frame_rates.csv")
    lines = [
        "### Table 3: the initial strain curve",
        "",
        read_table(folder / "table3_points.csv").to_markdown(index=False, floatfmt=".6g"),
        "",
        "The curve passes exactly through the paper's three points: exponential on [0, 0.5],",
        "Gaussian on [0.5, 1] (`lungbench/physiology.py`).",
        "",
        "![Table 3 curve](figures/table3_curve.png)",
        "",
        "### Operations per vertex per frame (counted by the tracer, not typed in)",
        "",
        ops.to_markdown(index=False, floatfmt=".3g"),
        "",
        "The paper's \"about 3 arithmetic operations\" is the vector-operation count of its own",
        "formula (a scalar product shot·s, a scalar-vector product, a vector add); counted as",
        "scalar flops it is 7, and 6 once shot·direction is precombined (2 vector operations).",
    ]
    nurbs = folder.parent / "nurbs_ops" / "ops.csv"
    if nurbs.exists():
        lines += ["", "NURBS point evaluation (see the `nurbs_ops` section):", "",
                  read_table(nurbs).to_markdown(index=False, floatfmt=".3g")]
    else:
        lines += ["", "The NURBS side of \"3 vs 81\" is counted once the `nurbs` method exists (issue 4)."]
    lines += [
        "",
        "### Frame rate of the per-frame update (NumPy, this machine's CPU)",
        "",
        rates[["n_vertices", "backend", "frame_median_s", "frame_p95_s", "fps", "copy_same_bytes_s",
               "ratio_to_copy"]].to_markdown(index=False, floatfmt=".4g"),
        "",
        "`copy_same_bytes_s` is an `np.copyto` moving as many bytes (read + written) as the update",
        "(72 bytes a vertex: rest and velocity read, positions written), timed in the same run;",
        "a frame includes the exact cubic volume solve. CPU: " + f"`{rates.device.iloc[0]}`.",
        "",
        "### Rest and inhaled lung (cf. the paper's figures 6–8)",
        "",
        "![rest and inhaled](figures/rest_inhaled.png)",
        "",
        "Colour: displacement magnitude (mm) on one scale; Southwell defaults, upright, "
        "a 1 L inhalation of the 4000-vertex phantom.",
    ]
    stiff = folder.parent / "stiffness" / "southwell_scale.csv"
    if stiff.exists():
        t = read_table(stiff)
        lines += ["", "### The stiffness claim", "",
                  t[["compliance_scale", "stiffness_scale", "shot_change", "solver_work", "solver_s"]].to_markdown(index=False, floatfmt=".3g"),
                  "", "Scaling every strain (i.e. the stiffness) by 10⁻³…10⁶ leaves the Southwell shot",
                  f"field unchanged to {t.shot_change.max():.1e} relative, at the same solver work: the",
                  "paper's claim holds for a *uniform* stiffness change (see `stiffness` for a stiff tumour)."]
    return "\n".join(lines)
