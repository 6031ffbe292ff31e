"""``accuracy`` — every method against the FEM references over a tidal schedule, at two
resolutions: the cavity-driven sliding reference (primary) and the uniform-traction one.
``fem_nrmse`` and the field angle per frame (same target volume), raw and after removing from
each field its best-fit rigid motion (Kabsch, per lung: where a constraint puts the lung does
not count); volume error, apex/base ratio, mesh quality, smoothness; per-method maps of the
rigid-removed |u − u_fem| at peak inhalation. A method is called closest only where its lead
exceeds the spread between the reference's own variants (P1/P2, Poisson ratio, constraint).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lungbench.harness.run.reference import against_references, unavailable, variant_spread
from lungbench.harness.io.results import write_table
from lungbench.harness.report.study_text import Tables, render
from lungbench.harness.measure.rigid import without_rigid
from lungbench.harness.run.runner import RunSpec, cached_mesh, current_session
from lungbench.harness.run.step_pool import run_steps
from lungbench.harness.run.steps import cached_step

ORDER = 50  # place in `make bench` (lower runs first)
NAME = "accuracy"
TITLE = "Accuracy against the FEM reference"
reads: dict = {}  # the report reads no other study's tables
DEFAULTS = {
    "meshes": ["anatomical:1000", "anatomical:4000"],
    "scenario": "upright",
    "schedule": {"name": "sine"},
    # the references, primary first; each with the variants whose spread bounds a ranking
    "references": [{"method": "fem", "params": {"loading": "cavity"},
                    "variants": [{"order": 2}, {"poisson": 0.3}, {"poisson": 0.45}]},
                   {"method": "fem", "params": {"loading": "traction"},
                    "variants": [{"poisson": 0.3}, {"poisson": 0.45}, {"constraint": "minimal"}]}],
    "spread_mesh": "",  # where the variants' spread is measured ("" = the first of meshes)
    "methods": [],  # [{method, params}]
    # worker processes for the meshes' comparisons and the spreads (0: one per core; 1: one after
    # another here): the same rows either way (`lungbench.harness.run.step_pool`)
    "workers": 0,
}
COLUMNS = ["mesh", "reference", "short_label", "status", "mean_fem_nrmse_rigid", "peak_fem_nrmse_rigid",
           "peak_fem_angle_rigid_deg", "mean_fem_nrmse", "peak_fem_nrmse", "peak_fem_angle_deg", "max_volume_error",
           "peak_apex_base_ratio", "max_flipped_triangles", "peak_min_triangle_quality", "peak_smoothness", "prepare_s",
           "frame_median_s", "reason"]
SPREAD_COLUMNS = ["mesh", "reference", "variant", "variant_label", "status", "fem_nrmse_rigid", "fem_angle_rigid_deg",
                  "fem_nrmse", "fem_angle_deg", "reason"]
TET_COLUMNS = ["mesh", "short_label", "n_tets", "min_dihedral_deg", "linear_solver", "solver_iterations", "tet_mesh_s",
               "solve_s"]


def _specs(cfg, mesh):
    return [RunSpec(mesh, e["method"], dict(e.get("params", {})), cfg["scenario"], {}, dict(cfg["schedule"]))
            for e in cfg["methods"]]


def references(cfg) -> list[tuple[dict, str]]:
    """``(entry, reason)`` per reference; ``reason`` says why this version cannot make it ("" if it
    can). A ``loading=traction`` entry runs as the plain ``fem`` where fem has no ``loading`` yet."""
    out = []
    for e in cfg["references"]:
        e = {"method": e["method"], "params": dict(e.get("params", {})), "variants": list(e.get("variants", []))}
        reason = unavailable(e["method"], e["params"])
        if reason and e["params"].get("loading") == "traction" and "loading" in reason:
            e["params"].pop("loading")
            reason = ""
        out.append((e, reason))
    return out


def method_cases(cfg: dict) -> list[tuple[str, dict]]:
    return [(e["method"], dict(e.get("params", {}))) for e in cfg["methods"]] + [
        (e["method"], e["params"]) for e, reason in references(cfg) if not reason]


def _spread_mesh(cfg) -> str:
    return cfg["spread_mesh"] or cfg["meshes"][0]


def steps(cfg: dict) -> int:
    usable = [e for e, reason in references(cfg) if not reason]
    return len(cfg["meshes"]) * (len(cfg["methods"]) + len(usable)) + sum(len(e["variants"]) for e in usable)


def compare_step(study: str, name: str, specs, refs, progress=None) -> list[dict]:
    """Every spec against every reference, each run made once, as one cached study step: per
    reference ``{"summaries", "rows", "peaks", "mids"}``."""
    def compute():
        result = against_references(specs, refs, progress)
        for s in result[0][0] if result else []:
            current_session().note(s)
        return [{"summaries": a, "rows": b, "peaks": c, "mids": d} for a, b, c, d in result]

    config = {"specs": [s.to_dict() for s in specs], "references": [r.to_dict() for r in refs]}
    return cached_step(study, name, config, compute, progress, ticks=len(specs) + len(refs))


def _references_on(cfg: dict, mesh: str, usable) -> list[RunSpec]:
    return [RunSpec(mesh, e["method"], e["params"], cfg["scenario"], {}, dict(cfg["schedule"])) for e in usable]


def _compare_job(cfg: dict, mesh: str, progress=None) -> list[dict]:
    """Every method against every usable reference on ``mesh`` (one cached step; module-level,
    so a worker process can run it)."""
    usable = [e for e, reason in references(cfg) if not reason]
    return compare_step(NAME, mesh, _specs(cfg, mesh), _references_on(cfg, mesh, usable), progress)


def _spread_job(spec: RunSpec, variants: list, base, progress=None) -> list[dict]:
    """A reference's own variants against it (one cached step)."""
    return cached_step(NAME, f"{spec.mesh}|spread|{spec.params}", {"reference": spec.to_dict(), "variants": variants},
                       lambda: variant_spread(spec, variants, base=base, progress=progress), progress,
                       ticks=len(variants))


def run(cfg: dict, out: Path, progress=None) -> None:
    usable = [e for e, reason in references(cfg) if not reason]
    missing = [{"reference": f"{e['method']}{e['params']}", "reason": reason} for e, reason in references(cfg) if reason]
    for m in missing:  # the bench's tally lists them beside the runs
        current_session().note({"short_label": m["reference"], "status": "skipped", "reason": m["reason"]})
    summaries, frames, pictures, strip, spread_jobs = [], [], {}, {}, []
    # each mesh's comparison is one cached step, and nothing here is timed but each run's own
    # prepare and frames: the meshes run side by side on `workers` processes
    per_mesh = run_steps(_compare_job, [(cfg, mesh) for mesh in cfg["meshes"]], cfg["workers"], progress,
                         forward_progress=True)
    for mesh, per_reference in zip(cfg["meshes"], per_mesh):
        refs = _references_on(cfg, mesh, usable)
        for k, (entry, part) in enumerate(zip(usable, per_reference)):
            summaries += part["summaries"]
            frames += part["rows"]
            peaks = part["peaks"]
            if k == 0 and mesh == cfg["meshes"][-1] and peaks:
                points, labels = cached_mesh(mesh).vertices, cached_mesh(mesh).components
                names = list(peaks)
                ref_u = without_rigid(points, peaks[names[0]], labels)  # the reference comes first
                for label in names[1:]:
                    pictures[label] = np.linalg.norm(without_rigid(points, peaks[label], labels) - ref_u, axis=1)
                strip = {label: (part["mids"][label], peaks[label]) for label in names}
            if mesh == _spread_mesh(cfg) and entry["variants"]:
                base = peaks.get(part["summaries"][0]["short_label"]) if part["summaries"] else None
                spread_jobs.append((refs[k], entry["variants"], base))
    spread = [r for rows in run_steps(_spread_job, spread_jobs, cfg["workers"], progress, forward_progress=True)
              for r in rows]
    write_table(out / "summary.csv", [{c: s.get(c) for c in COLUMNS} for s in summaries])
    write_table(out / "reference_spread.csv", [{c: r.get(c) for c in SPREAD_COLUMNS} for r in spread])
    if missing:
        write_table(out / "missing_references.csv", missing)
    write_table(out / "fem_meshes.csv", [{c: s.get(c) for c in TET_COLUMNS} for s in summaries
                                         if s["method"] == "fem" and s["short_label"] == s.get("reference")])
    write_table(out / "frames.csv", frames)
    mesh = cached_mesh(cfg["meshes"][-1])
    np.savez_compressed(out / "difference_maps.npz", vertices=mesh.vertices, faces=mesh.faces,
                        labels=np.array(list(pictures)), values=np.array(list(pictures.values())))
    np.savez_compressed(out / "breathing_strip.npz", vertices=mesh.vertices, faces=mesh.faces,
                        labels=np.array(list(strip)), mid=np.array([m for m, _ in strip.values()]),
                        peak=np.array([p for _, p in strip.values()]))


HEADLINE = ["mesh", "short_label", "status", "mean_fem_nrmse_rigid", "peak_fem_angle_rigid_deg", "mean_fem_nrmse",
            "peak_fem_angle_deg", "max_volume_error", "peak_apex_base_ratio", "max_flipped_triangles",
            "peak_min_triangle_quality", "peak_smoothness", "prepare_s", "frame_median_s"]


def plots(tables, figures: Path) -> None:
    """``accuracy_maps.png`` (|u − u_fem| at peak inhalation per method, one scale) and, where
    saved, ``breathing_strip.png``."""
    import matplotlib.pyplot as plt

    from lungbench.harness.io.figures import save
    from lungbench.harness.report.plotting import draw_surface

    data = tables.arrays("difference_maps.npz")
    labels, values = list(data["labels"]), data["values"]
    if len(labels):
        top = float(values.max()) if values.size else 1.0
        fig = plt.figure(figsize=(3.2 * len(labels), 3.6))
        for k, (label, v) in enumerate(zip(labels, values)):
            ax = fig.add_subplot(1, len(labels), k + 1, projection="3d")
            draw_surface(ax, data["vertices"], data["faces"], v, 0.0, top, cmap="magma")
            ax.set_title(label, fontsize=7)
        fig.suptitle(f"|u − u_fem| at peak inhalation, rigid motion removed from each (mm, one scale 0–{top:.2g})")
        save(fig, figures / "accuracy_maps.png")
    if tables.has("breathing_strip.npz"):
        _breathing_strip(tables.arrays("breathing_strip.npz"), figures)


def facts(tables) -> dict:
    """The references not run, each reference's headline table and ranking, the references' own
    spread, which figures exist, the FEM meshes."""
    summary, spread = tables["summary.csv"], tables.get("reference_spread.csv")
    order = list(dict.fromkeys(summary.reference.dropna())) if "reference" in summary else []
    parts = []
    for ref in order:
        part = summary[summary.reference == ref]
        parts.append({"ref": ref, "cavity": "loading=cavity" in ref, "table": part[[c for c in HEADLINE if c in part]],
                      "ranking": _ranking(part, ref, spread)})
    return {"missing": tables.get("missing_references.csv"), "references": parts,
            "spread": spread.drop(columns=["reason"]) if spread is not None and len(spread) else None,
            "maps": bool(len(tables.arrays("difference_maps.npz")["labels"])),
            "strip": tables.has("breathing_strip.npz"), "fem_meshes": tables.get("fem_meshes.csv")}


def report(folder: Path, figures: Path) -> str:
    tables = Tables(folder, reads)
    plots(tables, figures)
    return render(sys.modules[__name__], NAME, f=facts(tables))


def _ranking(part, ref: str, spread) -> list[dict]:
    """Per mesh with two or more ranked methods: the best two, the lead, and whether it beats the
    reference's own spread (``verdict``: ``closest``, ``within`` the spread, or ``unbounded``
    where the reference's variants were not run)."""
    own = spread[(spread.reference == ref) & (spread.status == "ok")] if spread is not None and len(spread) else None
    noise = float(own.fem_nrmse_rigid.max()) if own is not None and len(own) else None
    out = []
    for mesh, g in part.groupby("mesh", sort=False):
        ranked = g[(g.short_label != ref) & g.status.isin(["ok", "degraded"]) & g.mean_fem_nrmse_rigid.notna()]
        ranked = ranked.sort_values("mean_fem_nrmse_rigid")
        if len(ranked) < 2:
            continue
        best, second = ranked.iloc[0], ranked.iloc[1]
        gap = float(second.mean_fem_nrmse_rigid - best.mean_fem_nrmse_rigid)
        out.append({"mesh": mesh, "best": best, "second": second, "gap": gap, "noise": noise,
                    "noise_mesh": own["mesh"].iloc[0] if noise is not None else None,
                    "verdict": "unbounded" if noise is None else "closest" if gap > noise else "within"})
    return out


def _breathing_strip(strip, figures: Path) -> None:
    """Rest, mid and peak inhalation for every method, one colour scale."""
    import matplotlib.pyplot as plt

    from lungbench.harness.io.figures import save
    from lungbench.harness.report.plotting import draw_surface

    top = float(np.linalg.norm(strip["peak"], axis=2).max())
    rows = len(strip["labels"])
    fig = plt.figure(figsize=(7.5, 2.4 * rows))
    V, F = strip["vertices"], strip["faces"]
    every = [V + u for u in np.concatenate([strip["mid"], strip["peak"]])]
    limits = (np.min([x.min(axis=0) for x in every], axis=0), np.max([x.max(axis=0) for x in every], axis=0))
    for r, label in enumerate(strip["labels"]):
        for c, (title, u) in enumerate([("rest", np.zeros_like(V)), ("mid inhalation", strip["mid"][r]),
                                         ("peak inhalation", strip["peak"][r])]):
            ax = fig.add_subplot(rows, 3, 3 * r + c + 1, projection="3d")
            draw_surface(ax, V + u, F, np.linalg.norm(u, axis=1), 0.0, top, cmap="YlOrRd", limits=limits)
            ax.set_title(f"{label}: {title}" if c == 0 else title, fontsize=7)
    fig.suptitle(f"Breathing strip, every method on the same scenario (|u|, one scale 0–{top:.1f} mm)")
    save(fig, figures / "breathing_strip.png")
