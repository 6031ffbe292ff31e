"""``landmarks`` — every method scored on measured 4D-CT landmark motion (DIR-Lab cases 1–5,
``data/dirlab``; SPEC §11): per case, lung and method, the TRE of the predicted end-inhale
landmarks (harmonic extension of the surface motion; a method's own interior beside it), with
the baselines zero motion, uniform scaling to the same ΔV, and the in-sample affine floor.

The bundled surfaces are landmark envelopes, not segmentations: these numbers rank methods.
The cases are read from the repository's ``data/dirlab`` (not installed with the package); an
installed copy without them writes no rows and its report section says why.
"""
from __future__ import annotations

import functools
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from lungbench.core.files import atomic_write_text
from lungbench.harness.io.cases import ENVELOPE_CAVEAT, read_case
from lungbench.harness.io.results import write_table
from lungbench.harness.report.study_text import Tables, render
from lungbench.harness.run.landmarks import (DEEP_COLUMNS, DEFAULT_SETS, GIVEN_EI_METHODS, baseline_rows, deep_row,
                                             deep_schedule, default_methods, given_ei_rows, method_rows, pooled_means,
                                             schedule_for, surface_record, tidy, vector_rows)
from lungbench.harness.run.step_pool import run_steps
from lungbench.harness.run.steps import cached_step

ORDER = 70  # place in `make bench` (lower runs first)
NAME = "landmarks"
TITLE = "Real lungs: TRE on DIR-Lab 4D-CT landmarks"
reads: dict = {}  # the report reads no other study's tables
DATA = Path(__file__).resolve().parent.parent / "data" / "dirlab"
DEFAULTS = {
    "cases": ["case1", "case2", "case3", "case4", "case5"],  # folders of data/dirlab (or paths)
    "methods": [],  # empty: every registered method at its defaults, and fem[loading=cavity]
    "sets": list(DEFAULT_SETS),
    "schedule": {"inhale_s": 0.3, "hold_s": 0.5, "fps": 10.0},  # the dynamic methods' breath-hold
    # the cases the dynamic (stateful) methods run on: their explicit substeps make them the
    # slowest a lung, so `make bench` keeps them to these; `lungbench landmarks` runs them on all
    "dynamic_cases": ["case1", "case2", "case3", "case4", "case5"],
    # the case whose landmark vectors (measured and predicted, every method) the web page's
    # viewer shows: vectors.csv and surfaces.json; "" for none
    "viewer_case": "case1",
    # a deep breath (the physiology study's `deep`, deep_ml a lung) of every method on these
    # cases' lungs: does the surface stay unfolded on real lungs at depth (deep.csv)
    "deep_cases": ["case1"],
    "deep_fps": 2.5,
    # the cases whose lungs the target-surface methods are also given their measured end-inhale
    # surface on (GIVEN_EI_METHODS: the second table, "given the EI surface")
    "given_ei_cases": ["case1", "case2", "case3", "case4", "case5"],
    # worker processes for the steps (0: one per core; 1: one after another, in this process):
    # the values are the same either way (`lungbench.harness.run.step_pool`)
    "workers": 0,
}
BASELINE_ORDER = ("zero_motion", "uniform_scaling", "affine_fit")


def _methods(cfg) -> list[tuple[str, dict]]:
    from lungbench.harness.run.sweep import one_configuration

    if cfg["methods"]:
        return [(e["method"], dict(e.get("params", {}))) for e in cfg["methods"]]
    return [one_configuration(m) for m in default_methods()]


def _case_folders(cfg) -> list[Path]:
    return [Path(c) if Path(c).is_absolute() else DATA / c for c in cfg["cases"]]


def _stateful(method: str) -> bool:
    from lungbench.contract import registry

    return bool(registry.available()[method].stateful)


def _runs(cfg, case_folder: Path) -> list[tuple[str, dict]]:
    """The methods run on one case (the dynamic ones only on ``dynamic_cases``)."""
    dynamic = {Path(c).name for c in cfg["dynamic_cases"]}
    return [(m, p) for m, p in _methods(cfg) if not _stateful(m) or case_folder.name in dynamic]


def _deep_folders(cfg) -> list[Path]:
    return [f for f in _case_folders(cfg) if f.name in {Path(c).name for c in cfg["deep_cases"]}]


def _given_ei(cfg, folder: Path) -> bool:
    return folder.name in {Path(c).name for c in cfg["given_ei_cases"]}


def steps(cfg: dict) -> int:
    folders = _case_folders(cfg)
    return (2 * sum(len(_runs(cfg, f)) + len(GIVEN_EI_METHODS) * _given_ei(cfg, f) for f in folders)
            + 2 * len(_methods(cfg)) * len(_deep_folders(cfg)))  # the ticks of `_jobs` (two lungs a case)


def _content_hash(lung) -> str:
    h = hashlib.sha256(lung.mesh_path.read_bytes())
    if lung.label is not None:  # a label image: which lung of it, and the surface's size
        h.update(lung.mesh_ref.encode())
    h.update(np.ascontiguousarray(lung.landmarks.rest).tobytes() + np.ascontiguousarray(lung.landmarks.measured).tobytes())
    return h.hexdigest()[:20]


def _job_ticks(kind: str) -> int:
    """How far a job moves the bar (`steps` is their sum)."""
    return {"given": len(GIVEN_EI_METHODS), "baseline": 0}.get(kind, 1)


def _job_cost(kind: str, method: str) -> float:
    """A job's rough cost, to hand the dearest out first: the dynamic (stateful) methods step
    explicitly, tens of times a static method's time a lung, and a deep breath is longer still."""
    stateful = bool(method) and _stateful(method)
    return (10.0 if stateful else 1.0) * (2.0 if kind == "deep" else 1.0)


def _jobs(cfg: dict) -> list[tuple]:
    """Every step of the study as ``(kind, case folder, lung index, method, params, options)`` in
    the tables' order: per case and lung its baselines (``baseline``), its methods (``tre``) and the
    methods given its EI surface (``given``), then every method's deep breath on the ``deep_cases``
    lungs (``deep``)."""
    options = {"schedule": dict(cfg["schedule"]), "sets": list(cfg["sets"]), "deep_fps": cfg["deep_fps"]}
    jobs = []
    for folder in _case_folders(cfg):
        for i, lung in enumerate(read_case(folder).lungs):
            jobs.append(("baseline", str(folder), i, "", {}, options))
            jobs += [("tre", str(folder), i, m, p, options) for m, p in _runs(cfg, folder)]
            if _given_ei(cfg, folder) and lung.ei_mesh_path is not None:
                jobs.append(("given", str(folder), i, "", {}, options))
    for folder in _deep_folders(cfg):
        jobs += [("deep", str(folder), i, m, p, options) for i, _ in enumerate(read_case(folder).lungs)
                 for m, p in _methods(cfg)]
    return jobs


@functools.lru_cache(maxsize=2)
def _case_lung(folder: str, index: int):
    """``(case, lung, its mesh)``, read once a process for the jobs of the same lung (in the order
    of `_jobs` a lung's jobs come together)."""
    case = read_case(Path(folder))
    lung = case.lungs[index]
    return case, lung, lung.load_mesh()


def _job(kind: str, folder: str, index: int, method: str, params: dict, options: dict):
    """One step (`_jobs`): a lung's baseline rows, or (cached) the rows of a method on it, of the
    given-EI methods on it, or the row of a method's deep breath. Module-level, so a worker
    process can run it."""
    case, lung, mesh = _case_lung(folder, index)
    sets = options["sets"]
    if kind == "deep":
        schedule = deep_schedule(options["deep_fps"])
        base = {"case": case.name, "lung": lung.name, "side": lung.side, "rest_volume_ml": mesh.volume / 1000.0}
        key = {"lung": _content_hash(lung), "posture": case.posture, "side": lung.side, "method": method,
               "params": params, "schedule": schedule}
        return cached_step(NAME, f"deep|{case.name}|{lung.name}|{method}|{sorted(params.items())}", key,
                           lambda: deep_row(base, lung, case.posture, method, params, schedule))
    base = {"case": case.name, "lung": lung.name, "side": lung.side, "posture": case.posture,
            "dV_asked_ml": lung.delta_volume_ml, "rest_volume_ml": mesh.volume / 1000.0}
    if kind == "baseline":  # zero motion, uniform scaling, the affine floor: not cached (no method runs)
        return baseline_rows(base, lung, mesh, sets)
    if kind == "given":
        key = {"lung": _content_hash(lung), "ei": hashlib.sha256(lung.ei_mesh_path.read_bytes()).hexdigest()[:20],
               "posture": case.posture, "side": lung.side, "methods": list(GIVEN_EI_METHODS), "sets": sets}
        return cached_step(NAME, f"given-ei|{case.name}|{lung.name}", key, lambda: given_ei_rows(base, lung, mesh, sets))
    schedule = schedule_for(method, lung.delta_volume_ml, options["schedule"])
    key = {"lung": _content_hash(lung), "dV_ml": lung.delta_volume_ml, "posture": case.posture,
           "side": lung.side, "method": method, "params": params, "schedule": schedule, "sets": sets}
    return cached_step(NAME, f"{case.name}|{lung.name}|{method}|{sorted(params.items())}", key,
                       lambda: method_rows(base, lung, mesh, method, params, sets, schedule))


def run(cfg: dict, out: Path, progress=None) -> None:
    folders = _case_folders(cfg)
    missing = [str(f) for f in folders if not f.is_dir()]
    if missing:  # an installed copy: the cases live in the repository only
        write_table(out / "tre.csv", [{"case": m, "status": "skipped", "reason": "case folder not found "
                                       "(data/dirlab is used from the repository)"} for m in missing])
        return
    jobs = _jobs(cfg)
    # no step times anything, so they may run side by side
    values = run_steps(_job, jobs, cfg["workers"], progress, ticks=[_job_ticks(j[0]) for j in jobs],
                       costs=[_job_cost(j[0], j[3]) for j in jobs])
    done = {(j[0], j[1], j[2], j[3], repr(sorted(j[4].items()))): v for j, v in zip(jobs, values)}
    rows, vectors, surfaces = [], [], None
    for folder in folders:
        case = read_case(folder)
        for i, lung in enumerate(case.lungs):
            first = len(rows)
            rows += done["baseline", str(folder), i, "", "[]"]
            for method, params in _runs(cfg, folder):
                rows += done["tre", str(folder), i, method, repr(sorted(params.items()))]
            rows += done.get(("given", str(folder), i, "", "[]"), [])
            if folder.name == cfg["viewer_case"]:
                vectors += vector_rows([r for r in rows[first:] if not r.get("given")], lung)
        if folder.name == cfg["viewer_case"]:
            surfaces = surface_record(case)
    write_table(out / "tre.csv", tidy(rows))
    deep = [v for j, v in zip(jobs, values) if j[0] == "deep"]
    if deep:
        write_table(out / "deep.csv", [{c: r.get(c) for c in DEEP_COLUMNS} for r in deep])
    if surfaces is not None:
        write_table(out / "vectors.csv", vectors)
        atomic_write_text(out / "surfaces.json", json.dumps(surfaces, separators=(",", ":")) + "\n")


def _row_order(means) -> list[tuple[str, str]]:
    keys = list(dict.fromkeys(zip(means.variant, means.interior.fillna(""))))
    baselines = [k for b in BASELINE_ORDER for k in keys if k[0] == b]
    return baselines + [k for k in keys if k not in baselines]


def _name(variant: str, interior: str) -> str:
    return f"{variant} ({interior})" if interior else variant


def _set_tables(df) -> list[tuple[str, "object", "object"]]:
    """Per landmark set: (set, mean TRE per case table with its ``mean`` column, the rows scored)."""
    out = []
    for name in dict.fromkeys(df.set):
        part = df[df.set == name]
        means = pooled_means(part)
        means["interior"] = means.interior.fillna("")
        table = means.pivot_table(index=["variant", "interior"], columns="case", values="tre_mean_mm", sort=False)
        cases = list(dict.fromkeys(part.case))
        table = table.reindex(_row_order(means))[cases]
        table["mean"] = table.mean(axis=1, skipna=False)  # over every case, blank for a method run on fewer
        table.index = [_name(v, i) for v, i in table.index]
        out.append((name, table, part))
    return out


def _scored(tables):
    df = tables["tre.csv"]
    if "tre_mean_mm" not in df or df.tre_mean_mm.isna().all():
        return None
    df = df.copy()
    df["interior"] = df.interior.fillna("")
    df["given"] = df.given.fillna("").astype(str) if "given" in df else ""
    return df


def _volume_only(df):
    """The rows driven by the volume change alone (and the baselines): the main table."""
    return df[df.given == ""]


def _given_facts(df) -> list[dict]:
    """Per landmark set, the second table: the runs given the measured end-inhale surface, beside
    zero motion and the affine floor; with the status of those runs."""
    given = df[df.given != ""]
    if not len(given):
        return []
    base = df[(df.given == "") & df.variant.isin(["zero_motion", "affine_fit"])]
    out = []
    for name, table, part in _set_tables(pd.concat([base, given])):
        runs = part[(part.given != "") & (part.interior == "harmonic")]
        damaged = [f"{r.case} {r.lung}: {r.status} ({r.reason})" for r in runs.itertuples() if r.status != "ok"]
        out.append({"name": name, "table": _blank_missing(table.reset_index(names="method")), "runs": len(runs),
                    "damaged": damaged})
    return out


def plots(tables, figures: Path) -> None:
    """A bar chart of mean TRE per case for each landmark set (the baselines hatched)."""
    df = _scored(tables)
    for name, table, _ in _set_tables(_volume_only(df)) if df is not None else []:
        _plot(table.drop(columns="mean"), figures / f"landmarks_tre_{name}.png", name)


def facts(tables) -> dict:
    """What the template says, from ``tre.csv`` alone."""
    df = _scored(tables)
    if df is None:
        raw = tables["tre.csv"]
        return {"empty": "; ".join(sorted(set(raw.get("reason", ["no cases"]).astype(str)))), "sets": []}
    given = _given_facts(df)
    df = _volume_only(df)
    sets = [{"name": name, "table": _blank_missing(table.reset_index(names="method")), "figure": f"landmarks_tre_{name}.png",
             "axes": _axes(part)} for name, table, part in _set_tables(df)]
    deep = tables.get("deep.csv")
    vectors = tables.get("vectors.csv")
    shown = "" if vectors is None or not len(vectors) else (
        f"{vectors.case.iloc[0]} ({len(vectors[['set', 'lung', 'landmark']].drop_duplicates())} landmarks)")
    return {"empty": "", "sets": sets, "given": given, "runs": _volumes(df), "vectors": shown, **_deep_facts(deep),
            "caveat": ENVELOPE_CAVEAT[0].upper() + ENVELOPE_CAVEAT[1:]}


def report(folder: Path, figures: Path) -> str:
    tables = Tables(folder, reads)
    plots(tables, figures)
    return render(sys.modules[__name__], NAME, f=facts(tables))


def _plot(table, path, name) -> None:
    import matplotlib.pyplot as plt

    from lungbench.harness.io.figures import save

    fig, ax = plt.subplots(figsize=(max(6.0, 1.4 * len(table.columns) + 2), 3.6))
    width = 0.8 / max(len(table), 1)
    x = np.arange(len(table.columns))
    for k, (label, values) in enumerate(table.iterrows()):
        baseline = any(label.startswith(b) for b in BASELINE_ORDER)
        ax.bar(x + (k - (len(table) - 1) / 2) * width, values.to_numpy(dtype=float), width, label=label,
               hatch="//" if baseline else None, edgecolor="black" if baseline else None, linewidth=0.4)
    ax.set_xticks(x, table.columns, fontsize=8)
    ax.set_ylabel("mean TRE (mm)")
    ax.set_title(f"TRE per case, set {name} (hatched: baselines; affine: in-sample floor)", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    save(fig, path)


def _axes(part):
    import pandas as pd

    ok = part[part.tre_mean_mm.notna()].copy()
    cols = {"err_lr_mm": "LR (x)", "err_ap_mm": "AP (y)", "err_si_mm": "SI (z)", "tre_p95_mm": "p95 (lung mean)",
            "tre_max_mm": "max"}
    rows = []
    for (variant, interior), g in ok.groupby(["variant", "interior"], sort=False):
        weights = g.n_landmarks / g.n_landmarks.sum()
        row = {"method": _name(variant, interior)}
        row.update({label: float((g[c] * weights).sum()) for c, label in cols.items() if c != "tre_max_mm"})
        row["max"] = float(g.tre_max_mm.max())
        rows.append(row)
    return pd.DataFrame(rows)


def _volumes(df):
    runs = df[df.interior == "harmonic"].drop_duplicates(["case", "lung", "variant"])
    if not len(runs):
        return None
    g = runs.groupby("variant", sort=False)
    table = g.agg(runs=("status", "size"), ok=("status", lambda s: int((s == "ok").sum())),
                  degraded=("status", lambda s: int((s == "degraded").sum())),
                  dV_reached_min=("dV_reached_fraction", "min"), dV_reached_max=("dV_reached_fraction", "max"),
                  hold_drift_max=("hold_drift_fraction", lambda s: float(np.abs(s).max())),
                  outside=("n_outside", "sum"), outside_max_mm=("max_outside_mm", "max"))
    return table.reset_index()


def _blank_missing(table):
    """Cells of a method not run on that case (NaN) left blank in the Markdown table."""
    return table.astype(object).where(table.notna(), "")


def _deep_facts(deep) -> dict:
    """The deep-breath table and the runs that did not end ``ok``, each with its reason."""
    if deep is None or not len(deep):
        return {"deep": None, "deep_damaged": []}
    deep = deep.copy()
    deep["reason"] = deep.reason.fillna("").astype(str)
    table = deep[["case", "lung", "variant", "status", "max_flipped_triangles", "max_volume_error"]].rename(
        columns={"variant": "method", "max_flipped_triangles": "flipped triangles (max)",
                 "max_volume_error": "volume error (max)"})
    damaged = [f"`{r.variant}` on {r.case} {r.lung}: {r.status} ({r.reason})" for r in deep.itertuples()
               if r.status != "ok"]
    return {"deep": table, "deep_volume_ml": float(deep.dV_asked_ml.max()), "deep_damaged": damaged}
