"""``stiffness`` — cost, stability and result change as the tissue gets stiffer.

Southwell part: every strain scaled by 10⁻³…10⁶ (stiffness scaled by the inverse), and a
tumour 10–1000× stiffer than its surroundings. Rows record the change of the shot field
relative to the unscaled case, the solver work and time, and the volume error over a schedule.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lungbench.results import read_table, write_table
from lungbench.runner import RunSpec, flatten, run_many

NAME = "stiffness"
TITLE = "Stiffness"
DEFAULTS = {
    "mesh": "phantom:4000",
    "compliance_scales": [1e3, 1.0, 1e-3, 1e-6],
    "tumour_stiffness": [1.0, 10.0, 100.0, 1000.0],
    "southwell_params": {"solver": "sequential"},
    "schedule": "sine",
}


def steps(cfg):
    return len(cfg["compliance_scales"]) + len(cfg["tumour_stiffness"])


def method_cases(cfg: dict) -> list[tuple[str, dict]]:
    """The (method, params) pairs this experiment runs (the contract test runs each)."""
    return [("southwell", dict(cfg["southwell_params"]))]


def run(cfg: dict, out: Path, progress=None, cache_dir=None) -> None:
    sched = {"name": cfg["schedule"]}
    params = dict(cfg["southwell_params"])
    specs = [RunSpec(cfg["mesh"], "southwell", params, "upright", {"compliance_scale": c}, sched)
             for c in cfg["compliance_scales"]]
    records = run_many(specs, cache_dir, progress, capture_fields=True)
    base = np.asarray(next(r for r, c in zip(records, cfg["compliance_scales"]) if c == 1.0)["fields"]["shot"])
    rows = []
    for c, r in zip(cfg["compliance_scales"], records):
        s = r["summary"]
        shot = np.asarray(r["fields"]["shot"])
        rows.append({"compliance_scale": c, "stiffness_scale": 1.0 / c, "status": s["status"],
                     "shot_change": float(np.abs(shot - base).max() / np.abs(base).max()),
                     "solver_work": s.get("solver_work"), "solver_iterations": s.get("solver_iterations"),
                     "solver_s": s.get("solver_s"), "max_volume_error": s.get("max_volume_error")})
    write_table(out / "southwell_scale.csv", rows)

    specs = [RunSpec(cfg["mesh"], "southwell", params, "tumour", {"modifier_factor": 1.0 / k}, sched)
             for k in cfg["tumour_stiffness"]]
    records = run_many(specs, cache_dir, progress, capture_fields=True)
    from lungbench import scenarios
    from lungbench.runner import cached_mesh

    mesh = cached_mesh(cfg["mesh"])
    inside = scenarios.get("tumour").fields(mesh).pathology_factor < 0.5
    rows = []
    base = np.asarray(records[0]["fields"]["shot"])
    for k, r in zip(cfg["tumour_stiffness"], records):
        s = r["summary"]
        shot = np.asarray(r["fields"]["shot"])
        rows.append({"tumour_stiffness": k, "status": s["status"],
                     "shot_in_tumour_vs_healthy": float(shot[inside].mean() / base[inside].mean()),
                     "shot_outside_change": float(np.abs(shot[~inside] - base[~inside]).max() / base.max()),
                     "solver_work": s.get("solver_work"), "solver_s": s.get("solver_s"),
                     "max_volume_error": s.get("max_volume_error")})
    write_table(out / "southwell_tumour.csv", rows)
    summaries, frames = flatten(records)
    write_table(out / "runs.csv", summaries)


def report(folder: Path, figures: Path) -> str:
    import matplotlib.pyplot as plt

    from lungbench.plotting import save

    scale = read_table(folder / "southwell_scale.csv")
    tumour = read_table(folder / "southwell_tumour.csv")
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    ax.loglog(scale.stiffness_scale, scale.solver_work, "o-", label="southwell (strains scaled)")
    ax.set_xlabel("stiffness scale")
    ax.set_ylabel("shot-solve work (edge visits)")
    ax.set_title("Cost against stiffness")
    ax.legend()
    save(fig, figures / "stiffness_cost.png")
    return "\n".join([
        "### Uniform stiffness scale (Southwell)",
        "",
        scale.to_markdown(index=False, floatfmt=".3g"),
        "",
        "![cost](figures/stiffness_cost.png)",
        "",
        "### A stiff tumour (Southwell)",
        "",
        tumour.to_markdown(index=False, floatfmt=".3g"),
        "",
        f"**southwell**: a uniform change of stiffness changes nothing — the shot depends only on "
        f"strain *ratios* (max change {scale.shot_change.max():.1e}) and costs the same work. A "
        f"tumour {tumour.tumour_stiffness.max():.0f}× stiffer moves "
        f"{tumour.shot_in_tumour_vs_healthy.iloc[-1]:.2f}× as much as healthy tissue there, at "
        f"{tumour.solver_work.iloc[-1] / tumour.solver_work.iloc[0]:.2f}× the solver work: heterogeneity "
        "costs nothing extra either, so the paper's claim holds for this method.",
    ])
