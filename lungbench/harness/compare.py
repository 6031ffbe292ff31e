"""``lungbench compare OLD NEW``: two result folders, table by table, asv-style.

Every CSV under OLD is matched with the same path under NEW. Rows are matched by their case:
the text columns (the full ``label``, ``mesh``, ``scenario``, ``variant``, ...) and the numeric
case columns of `CASE_COLUMNS` (``n_vertices``, ``frame``, ``rho``, ...), with the order of
repeats as a last resort. Then:

* the numbers that legitimately vary between CPUs (iteration counts of iterative solvers,
  residuals below their solver's tolerance) are judged by their own rules, declared by column
  name in `lungbench.harness.compare_rules`;
* any other non-timing number must agree within the tolerance: ``|new − old| ≤ tol·(|old| + scale)``,
  ``scale`` being the largest ``|old|`` of that column (so values near zero are judged on the
  column's scale), or to within `ROUNDING` (1e-12: a column that is all rounding, such as a
  converged solve's residual, differs by that much from CPU to CPU); a row of a method that
  reproduces only to a looser floor (``Method.reproducible_to``: ``arap``'s single-precision
  rotations) is judged to that floor; text must be equal;
* a timing (a column in seconds: ``*_s``, ``*_ms``, ``*_us``, ``seconds``) is a ratio new/old,
  listed beyond ``factor``; slower beyond ``factor`` is a regression when both folders come from
  the same machine (the CPU model and core count, and the GPU, of their ``metadata.json``), and
  only listed when they do not (or with ``ignore_timings``); timings under ``min_seconds`` in
  both are noise and not judged; rates derived from timings (``fps``, ``speedup``, ...) are not
  judged at all, nor are the timings of tables timed beside other workers
  (`lungbench.harness.compare_rules.CONCURRENTLY_TIMED`: ``accuracy``);
* a run ``ok`` in OLD and not ``ok`` in NEW is a new failure; a row of OLD missing from NEW, or
  a table of OLD that ``bench`` writes (`bench_writes`) missing from NEW, is missing. Both
  are regressions. A table that another tool wrote into OLD (``viewer_frame_times.csv``, from
  ``python -m lungbench.harness.report.browser``) and NEW lacks is named, not missing. Run metadata
  columns (versions, git SHA, CPU) are not compared.

The last line says the verdict: ``compare: no regression (N tables, M rows)`` or
``compare: K regression(s) (N tables, M rows)``.
"""
from __future__ import annotations

import functools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from lungbench.core.errors import UserError
from lungbench.harness import compare_rules as rules
from lungbench.harness.io.results import CutShort, read_table

#: numeric columns that say which case a row is (not results)
CASE_COLUMNS = ("n_vertices", "frame", "time_s", "stiffness_scale", "compliance_scale", "tumour_stiffness", "rho",
                "r", "n_tets", "rational", "tol", "physical_rho", "one_over_1_minus_rho", "one_minus_rho",
                "scenario_modifier_factor", "scenario_compliance_scale")
#: columns that describe the machine or the code, not the result
METADATA_COLUMNS = ("git_sha", "python", "platform", "cpu", "cpu_count", "numpy", "scipy", "warp-lang", "meshio",
                    "pandas", "matplotlib", "scikit-fem", "geomdl", "pyamg", "tetgen", "run_key", "device")
#: free text that may carry numbers measured in the run
TEXT_NOT_COMPARED = ("reason", "update_on", "timed")
#: numbers closer than this agree, whatever their column's scale: lungbench's quantities (mm, mL,
#: seconds, ratios) mean nothing below it, and columns that are all rounding (a converged solve's
#: residual, the 1e-14 volume error of an exact control) differ by that much from CPU to CPU
ROUNDING = 1e-12
_SECONDS = re.compile(r"(_s|_ms|_us|^seconds)$")
_RATES = re.compile(r"(fps|speedup|per_second|ratio_to_copy|tb_per_s|_per_point|_slope|frame_ms|substep_ms)")
#: columns in seconds that are not timings of the work (physical times and steps)
NOT_TIMINGS = ("time_s", "dt_s", "dt_stable_s", "period_s")
_UNIT = {"_ms": 1e-3, "_us": 1e-6}


def is_timing(column: str) -> bool:
    return column not in NOT_TIMINGS and bool(_SECONDS.search(column))


def is_rate(column: str) -> bool:
    return bool(_RATES.search(column)) and not is_timing(column)


@dataclass
class Comparison:
    old: Path
    new: Path
    same_machine: bool
    machines: tuple[str, str]
    tables: int = 0
    rows: int = 0
    changed: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    missing: list = field(default_factory=list)
    slower: list = field(default_factory=list)
    faster: list = field(default_factory=list)
    added: list = field(default_factory=list)
    timings_judged: bool = True
    not_compared: list = field(default_factory=list)
    not_bench: list = field(default_factory=list)  # tables of OLD, absent from NEW, that bench does not write

    @property
    def regressions(self) -> int:
        return len(self.changed) + len(self.failures) + len(self.missing) + (len(self.slower) if self.timings_judged else 0)

    def lines(self, tolerance: float, factor: float, per_table: int = 12) -> list[str]:
        out = [f"old: {self.old} ({self.machines[0]})", f"new: {self.new} ({self.machines[1]})",
               f"{self.tables} tables, {self.rows} rows matched; numbers agree within tol = {tolerance:g} "
               f"(|new - old| <= tol * (|old| + column scale)); timings listed beyond x{factor:g}"
               + ("" if self.timings_judged else (" (not judged: different machines)" if not self.same_machine
                                                   else " (not judged: --ignore-timings)"))]
        out += [f"not compared: {d} (a separate run in OLD, absent from NEW)" for d in self.not_compared]
        out += [f"not compared: {t} (in OLD only; bench does not write it)" for t in self.not_bench]
        for title, items in (("MISSING", self.missing), ("NEW FAILURE", self.failures), ("CHANGED", self.changed),
                             ("SLOWER", self.slower), ("FASTER", self.faster), ("NEW", self.added)):
            shown: dict = {}
            for item in items:  # at most `per_table` lines of a kind for one table, then a count
                table = item.split(":", 1)[0]
                shown[table] = shown.get(table, 0) + 1
                if shown[table] <= per_table:
                    out.append(f"{title:<11} {item}")
            out += [f"{title:<11} {table}: ... and {n - per_table} more" for table, n in shown.items() if n > per_table]
        verdict = (f"{self.regressions} regression(s)" if self.regressions else "no regression")
        out.append(f"compare: {verdict} ({self.tables} tables, {self.rows} rows)")
        return out


def _machine(folder: Path) -> tuple[str, tuple]:
    path = folder / "metadata.json"
    try:
        meta = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, json.JSONDecodeError):
        meta = {}
    ident = (meta.get("cpu"), meta.get("cpu_count"), meta.get("gpu") or "")
    text = (f"{meta.get('cpu_count', '?')}-core {meta.get('cpu', 'unknown CPU')}" + (f", {meta['gpu']}" if meta.get("gpu") else "")
            + f", git {meta.get('git_sha', '?')}")
    return text, ident


def _tables(folder: Path) -> dict[str, Path]:
    return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*.csv"))
            if "runs" not in p.relative_to(folder).parts[:-1]}


def _read(path: Path):
    try:
        return read_table(path)
    except CutShort:
        return "unreadable (cut short: its last line is incomplete)"
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        return f"unreadable ({type(exc).__name__})"


def bench_writes(table: str) -> bool:
    """Whether ``bench`` writes ``table`` (a path under a results folder): it writes each
    study's tables into the study's own folder (``OUT/<study>/``, ``OUT/gpu/<study>/``), never
    at the top of a results folder, where other tools put theirs (the browser check's
    ``viewer_frame_times.csv``)."""
    parts = table.split("/")
    if parts[0] == "gpu":
        parts = parts[1:]
    return len(parts) >= 2


def _is_text(series: pd.Series) -> bool:
    return series.dtype == object or pd.api.types.is_string_dtype(series)


#: with a ``label`` column, the text columns that say which case a row is, beside the label
LABELLED_CASE = ("label", "mesh", "scenario", "schedule", "schedule_spec", "variant", "device")


def _keys(df: pd.DataFrame) -> list[str]:
    """The columns that say which case a row is, in the table's order: the full label and the
    case (mesh, scenario, schedule, ...) where there is a label, else every text column; and the
    numeric case columns."""
    if "label" in df.columns:
        return [c for c in df.columns if c in LABELLED_CASE or c in CASE_COLUMNS]
    return [c for c in df.columns if c in CASE_COLUMNS or (
        _is_text(df[c]) and c not in METADATA_COLUMNS and c not in TEXT_NOT_COMPARED and c != "status")]


def _index(df: pd.DataFrame, keys: list[str]) -> dict:
    ids = ["|".join(map(str, row)) for row in df[keys].itertuples(index=False)] if keys else [""] * len(df)
    seen, out = {}, {}
    for i, key in zip(df.index, ids):
        n = seen.get(key, 0)
        seen[key] = n + 1
        out[(key, n)] = i
    return out


def _describe(keys, key) -> str:
    text, n = key
    parts = [f"{k}={v}" for k, v in zip(keys, text.split("|"))] if keys else []
    return ", ".join(p for p in parts if not p.endswith("=nan")) + (f" (#{n + 1})" if n else "")


def _number(v):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x


def compare_folders(old, new, factor: float = rules.FACTOR, tolerance: float = 1e-6, min_seconds: float = rules.MIN_SECONDS,
                    ignore_timings: bool = False) -> Comparison:
    old, new = Path(old), Path(new)
    for f in (old, new):
        if not f.is_dir():
            raise UserError(f"compare: {f} is not a results folder")
        if not (f / "metadata.json").exists() and not _tables(f):
            raise UserError(f"compare: {f} holds no results (no metadata.json, no tables); "
                            f"run `lungbench bench --out {f}` first")
    if not factor > 1.0:
        raise UserError(f"compare: --factor must be above 1, got {factor}")
    if not tolerance >= 0.0:
        raise UserError(f"compare: --tolerance must be zero or positive, got {tolerance}")
    (old_text, old_id), (new_text, new_id) = _machine(old), _machine(new)
    same = old_id == new_id and old_id[0] is not None
    result = Comparison(old, new, same, (old_text, new_text), timings_judged=same and not ignore_timings)
    old_tables, new_tables = _tables(old), _tables(new)
    if not old_tables:
        raise UserError(f"compare: {old} holds no result tables (*.csv)")
    result.added = [f"table {t}" for t in new_tables if t not in old_tables]
    # a subfolder with its own metadata.json is a separate run (results/gpu: `make bench-gpu`):
    # compared when both have it, else named and left out; a study's own record inside a GPU
    # run (its metadata.json names the "study") is not a separate run
    separate = {p.parent.relative_to(old).as_posix() for p in old.glob("*/metadata.json") if not _is_study_record(p)}
    result.not_compared = sorted(f"{d}/" for d in separate if not (new / d / "metadata.json").exists())
    for name, path in old_tables.items():
        if any(name.startswith(d) for d in result.not_compared):
            continue
        if name not in new_tables:
            if bench_writes(name):
                result.missing.append(f"table {name}")
            else:
                result.not_bench.append(name)
            continue
        a, b = _read(path), _read(new_tables[name])
        if isinstance(a, str) or isinstance(b, str):
            if isinstance(b, str):
                result.missing.append(f"table {name}: {b}")
            else:  # the old side cannot be compared with: said, so a pass never hides it
                result.missing.append(f"table {name}: the old one is {a}")
            continue
        result.tables += 1
        _compare_table(name, a, b, result, factor, tolerance, min_seconds, _smoke(old))
    return result


def _compare_table(name, a, b, result, factor, tolerance, min_seconds, smoke=False):
    keys = _keys(a)
    ia, ib = _index(a, keys), _index(b, [k for k in keys if k in b.columns]) if all(k in b.columns for k in keys) else {}
    if keys and not all(k in b.columns for k in keys):
        result.missing.append(f"{name}: columns {', '.join(k for k in keys if k not in b.columns)}")
        return
    for key in ib:
        if key not in ia:
            result.added.append(f"{name}: {_describe(keys, key)}")
    scale = {c: a[c].abs().max() for c in a.columns if pd.api.types.is_numeric_dtype(a[c]) and a[c].dtype != bool}
    for key, i in ia.items():
        where = f"{name}: {_describe(keys, key)}"
        if key not in ib:
            result.missing.append(where)
            continue
        result.rows += 1
        ra, rb = a.loc[i], b.loc[ib[key]]
        if "status" in a.columns and "status" in b.columns and ra["status"] == "ok" and rb["status"] != "ok":
            reason = rb.get("reason", "")
            result.failures.append(f"{where}: {rb['status']}" + (f" ({reason})" if isinstance(reason, str) and reason else ""))
            continue
        row_tolerance = max(tolerance, method_floor(ra)) if tolerance > 0 else 0.0  # --tolerance 0: exact
        solver_tol = rules.solver_tolerance(name, ra, smoke) if tolerance > 0 else None
        for c in a.columns:
            if c in keys or c in METADATA_COLUMNS or c in TEXT_NOT_COMPARED or is_rate(c):
                continue
            if c not in b.columns:
                result.missing.append(f"{where}: column {c}")
                continue
            va, vb = ra[c], rb[c]
            if is_timing(c):
                if not rules.timed_concurrently(name):
                    _timing(where, c, va, vb, result, factor, min_seconds)
                continue
            xa, xb = _number(va), _number(vb)
            if xa is not None and xb is not None and not isinstance(va, str) and not isinstance(vb, str):
                if math.isnan(xa) and math.isnan(xb):
                    continue
                if tolerance > 0 and _varies_between_cpus(c, xa, xb, solver_tol):
                    continue
                s = scale.get(c, 0.0)
                s = 0.0 if s is None or (isinstance(s, float) and math.isnan(s)) else float(s)
                if math.isnan(xa) or math.isnan(xb) or abs(xb - xa) > max(row_tolerance * (abs(xa) + s), ROUNDING):
                    result.changed.append(f"{where}: {c} {xa:.6g} -> {xb:.6g}")
            elif not (pd.isna(va) and pd.isna(vb)) and str(va) != str(vb):
                result.changed.append(f"{where}: {c} {va!r} -> {vb!r}")


def _varies_between_cpus(column: str, old: float, new: float, solver_tol: float | None) -> bool:
    """Whether ``old`` and ``new`` agree by a rule of `lungbench.harness.compare_rules`:
    iteration counts within their band, numbers a solver drives below its tolerance both
    below it."""
    if math.isnan(old) or math.isnan(new):
        return False
    if rules.is_iteration_count(column):
        return rules.iterations_agree(old, new)
    return rules.is_below_tolerance(column) and rules.both_below(old, new, solver_tol)


def _smoke(folder: Path) -> bool:
    """Whether ``folder`` holds a smoke bench (its ``metadata.json`` says so)."""
    try:
        return bool(json.loads((folder / "metadata.json").read_text()).get("smoke"))
    except (OSError, ValueError, AttributeError):
        return False


def _is_study_record(path: Path) -> bool:
    try:
        return "study" in json.loads(path.read_text())
    except (OSError, ValueError, TypeError):
        return False


def method_floor(row) -> float:
    """The reproducibility floor (``Method.reproducible_to``) of the method a row comes from,
    found from its ``method``, ``label`` or ``short_label`` column; 0 when there is none, or the
    method is not installed here."""
    for column in ("method", "label", "short_label"):
        value = row.get(column)
        if isinstance(value, str) and value:
            floor = _floor_of(value.split("[", 1)[0])
            if floor is not None:
                return floor
    return 0.0


@functools.lru_cache(maxsize=None)
def _floor_of(name: str) -> float | None:
    """``reproducible_to`` of the method called ``name`` (0.0 without one); None when no such
    method can be loaded here (a plugin that is not installed, or fails to import)."""
    from lungbench.contract import registry

    try:
        cls = registry.available().get(name)
    except Exception:  # noqa: BLE001 - a broken plugin must not stop a comparison
        return None
    return None if cls is None else float(cls.reproducible_to or 0.0)


def _timing(where, column, va, vb, result, factor, min_seconds):
    xa, xb = _number(va), _number(vb)
    if xa is None or xb is None or not (xa > 0 and xb > 0) or math.isinf(xa) or math.isinf(xb):
        return
    unit = next((u for suffix, u in _UNIT.items() if column.endswith(suffix)), 1.0)
    if max(xa, xb) * unit < min_seconds:
        return
    ratio = xb / xa
    text = f"{where}: {column} {xa:.3g} -> {xb:.3g} (x{ratio:.2f})"
    if ratio > factor:
        result.slower.append(text)
    elif ratio < 1.0 / factor:
        result.faster.append(text)


def compare_command(args) -> int:
    """``lungbench compare``: 0 without a regression, 1 with one (2, a user error, from the CLI)."""
    result = compare_folders(args.old, args.new, factor=args.factor, tolerance=args.tolerance,
                             min_seconds=args.min_seconds, ignore_timings=args.ignore_timings)
    lines = result.lines(args.tolerance, args.factor)
    print("\n".join(lines))
    if result.regressions:  # a non-ok ending says so on stderr too, in one line (the verdict)
        import sys

        print(f"lungbench: {lines[-1]}", file=sys.stderr)
    return 1 if result.regressions else 0


def save_reference(src, dst, max_bytes: int = 64_000) -> list[str]:
    """Copy the result tables of ``src`` (CSVs up to ``max_bytes``, ``metadata.json`` and, when
    there is one, ``timings.json``: the bench's progress bar predicts from it) into ``dst``,
    replacing what was there: reference rows to compare later runs with."""
    import shutil

    from lungbench.core.files import atomic_write_bytes

    src, dst = Path(src), Path(dst)
    tables = [rel for rel, p in _tables(src).items() if p.stat().st_size <= max_bytes]
    if not tables:
        raise UserError(f"{src} holds no result tables; run the bench into it first")
    if dst.exists():
        shutil.rmtree(dst)
    for rel in tables + ["metadata.json"] + (["timings.json"] if (src / "timings.json").is_file() else []):
        atomic_write_bytes(dst / rel, (src / rel).read_bytes())
    return tables
