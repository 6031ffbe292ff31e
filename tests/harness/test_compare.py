"""``lungbench compare``: rows matched by label and case, tolerance, timings, exit codes."""
import json
import subprocess
import sys

import pandas as pd

from lungbench.harness.compare import compare_folders, is_timing


def _folder(path, cpu="cpu A", rows=None):
    path.mkdir(parents=True)
    (path / "metadata.json").write_text(json.dumps({"cpu": cpu, "cpu_count": 2, "git_sha": "abc"}))
    (path / "study").mkdir()
    rows = rows or [
        {"label": "m[a=1]", "n_vertices": 255, "status": "ok", "reason": "", "max_volume_error": 1e-3, "prepare_s": 0.5,
         "dt_s": 1e-4},
        {"label": "m[a=1]", "n_vertices": 1000, "status": "ok", "reason": "", "max_volume_error": 2e-3, "prepare_s": 2.0,
         "dt_s": 1e-4},
        {"label": "m[a=2]", "n_vertices": 255, "status": "ok", "reason": "", "max_volume_error": 1e-16, "prepare_s": 0.4,
         "dt_s": 1e-4}]
    pd.DataFrame(rows).to_csv(path / "study" / "runs.csv", index=False)
    return rows


class _Result:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def _cli(*args):
    """``lungbench compare ARGS`` in this process (the exit code, stdout and stderr of the CLI)."""
    import contextlib
    import io

    from lungbench.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["compare", *map(str, args)])
    return _Result(code, out.getvalue(), err.getvalue())


def test_the_command_line_exit_code():
    p = subprocess.run([sys.executable, "-m", "lungbench", "compare", "nowhere-old", "nowhere-new"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "not a results folder" in p.stderr and "Traceback" not in p.stderr


def test_timing_columns():
    assert is_timing("prepare_s") and is_timing("frame_ms") and is_timing("seconds")
    assert not is_timing("time_s") and not is_timing("dt_s") and not is_timing("max_volume_error")


def test_identical_folders_pass_and_a_doctored_row_fails(tmp_path):
    rows = _folder(tmp_path / "old")
    _folder(tmp_path / "new", rows=[dict(r) for r in rows])
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 0, p.stdout
    assert "1 tables, 3 rows matched" in p.stdout and "no regression" in p.stdout
    doctored = [dict(r) for r in rows]
    doctored[1]["max_volume_error"] = 2.1e-3  # 5 % off
    doctored[2]["max_volume_error"] = 3e-16  # noise near zero: within tol of the column's scale
    _folder(tmp_path / "bad", rows=doctored)
    p = _cli(tmp_path / "old", tmp_path / "bad")
    assert p.returncode == 1
    changed = [line for line in p.stdout.splitlines() if line.startswith("CHANGED")]
    assert changed == ["CHANGED     study/runs.csv: label=m[a=1], n_vertices=1000: max_volume_error 0.002 -> 0.0021"]
    assert _cli(tmp_path / "old", tmp_path / "bad", "--tolerance", "0.1").returncode == 0


def test_new_failures_missing_rows_and_timings(tmp_path):
    rows = _folder(tmp_path / "old")
    worse = [dict(r) for r in rows[:2]]
    worse[0].update(status="unstable", reason="blew up at frame 3")
    worse[1]["prepare_s"] = 5.0  # x2.5 slower: beyond the noise of two idle runs (FACTOR)
    _folder(tmp_path / "new", rows=worse)
    r = compare_folders(tmp_path / "old", tmp_path / "new")
    assert r.same_machine and r.failures == ["study/runs.csv: label=m[a=1], n_vertices=255: unstable (blew up at frame 3)"]
    assert r.missing == ["study/runs.csv: label=m[a=2], n_vertices=255"]
    assert r.slower == ["study/runs.csv: label=m[a=1], n_vertices=1000: prepare_s 2 -> 5 (x2.50)"]
    assert r.regressions == 3
    assert compare_folders(tmp_path / "old", tmp_path / "new", factor=3.0).slower == []


def test_millisecond_timings_are_noise_a_real_slowdown_is_not(tmp_path):
    """A single few-millisecond timing jitters by several times between two idle runs (1.5 ->
    6.7 ms for one solve, two `make bench` runs on the CI machine): under MIN_SECONDS in both it
    is not judged; one that grows past it is."""
    from lungbench.harness.compare_rules import MIN_SECONDS

    rows = _folder(tmp_path / "old", rows=[{**r, "prepare_s": 0.00152} for r in _folder(tmp_path / "base")])
    _folder(tmp_path / "noise", rows=[{**r, "prepare_s": 0.00666} for r in rows])
    assert 0.00666 < MIN_SECONDS and compare_folders(tmp_path / "old", tmp_path / "noise").regressions == 0
    _folder(tmp_path / "slow", rows=[{**r, "prepare_s": 0.5} for r in rows])
    slow = compare_folders(tmp_path / "old", tmp_path / "slow")
    assert slow.regressions == len(rows) and all("prepare_s 0.00152 -> 0.5" in t for t in slow.slower)


def test_timings_of_another_machine_are_listed_not_judged(tmp_path):
    rows = _folder(tmp_path / "old")
    slow = [dict(r, prepare_s=r["prepare_s"] * 10) for r in rows]
    _folder(tmp_path / "new", cpu="cpu B", rows=slow)
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 0 and p.stdout.count("SLOWER") == 3 and "different machines" in p.stdout
    assert "cpu A" in p.stdout and "cpu B" in p.stdout  # both machines named


def test_user_errors_exit_2(tmp_path):
    _folder(tmp_path / "old")
    p = _cli(tmp_path / "old", tmp_path / "nowhere")
    assert p.returncode == 2 and "not a results folder" in p.stderr
    (tmp_path / "empty").mkdir()
    p = _cli(tmp_path / "old", tmp_path / "empty")  # a folder, but no results in it
    assert p.returncode == 2 and "holds no results" in p.stderr
    p = _cli(tmp_path / "old", tmp_path / "old", "--factor", "0.5")
    assert p.returncode == 2 and "--factor" in p.stderr


def test_a_separate_gpu_run_in_old_only_is_named_not_missing(tmp_path):
    rows = _folder(tmp_path / "old")
    _folder(tmp_path / "old" / "gpu")  # results/gpu: `make bench-gpu`, its own metadata.json
    _folder(tmp_path / "new", rows=[dict(r) for r in rows])
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 0 and "not compared: gpu/" in p.stdout, p.stdout


def test_rounding_sized_columns_agree_and_a_worse_solve_is_changed(tmp_path):
    """Columns that are all rounding (a direct solve's residual: 1.6e-14 on one CPU, 1.8e-14 on
    another; an exact control's volume error) pass; a residual that grew past 1e-12 does not."""
    rows = [{"solver": "direct", "residual": 1.59872e-14, "iterations": 1, "max_volume_error": 1.21e-14},
            {"solver": "cg", "residual": 5.9817e-11, "iterations": 40, "max_volume_error": 9.3e-15}]
    _folder(tmp_path / "old", rows=rows)
    _folder(tmp_path / "new", rows=[{**rows[0], "residual": 1.77636e-14, "max_volume_error": 1.12e-14},
                                    {**rows[1], "residual": 5.98153e-11}])
    assert _cli(tmp_path / "old", tmp_path / "new").returncode == 0
    _folder(tmp_path / "worse", rows=[rows[0], {**rows[1], "residual": 3e-10}])
    p = _cli(tmp_path / "old", tmp_path / "worse")
    assert p.returncode == 1 and "residual 5.9817e-11 -> 3e-10" in p.stdout


def test_a_method_reproducible_to_a_floor_is_judged_to_it(tmp_path):
    """arap (single-precision rotations in libigl) declares ``reproducible_to`` = 1e-4: its rows
    agree at 1.3e-5 (two CPUs, measured), a 1e-3 change still fails, and another method's row
    with the same change fails at the default 1e-6."""
    from methods.arap import Arap

    assert Arap.reproducible_to == 1e-4
    rows = [{"method": "arap", "label": "arap[domain=volume]", "upper_third_cc_mm": 0.2},
            {"method": "southwell", "label": "southwell[rho=0.9]", "upper_third_cc_mm": 0.2}]
    _folder(tmp_path / "old", rows=rows)
    _folder(tmp_path / "near", rows=[{**rows[0], "upper_third_cc_mm": 0.2 * (1 + 1.3e-5)}, rows[1]])
    assert _cli(tmp_path / "old", tmp_path / "near").returncode == 0
    _folder(tmp_path / "far", rows=[{**rows[0], "upper_third_cc_mm": 0.2 * (1 + 1e-3)}, rows[1]])
    assert _cli(tmp_path / "old", tmp_path / "far").returncode == 1
    _folder(tmp_path / "other", rows=[rows[0], {**rows[1], "upper_third_cc_mm": 0.2 * (1 + 1.3e-5)}])
    p = _cli(tmp_path / "old", tmp_path / "other")
    assert p.returncode == 1 and "southwell" in p.stdout and "arap" not in p.stdout


def test_a_gpu_studys_own_record_is_not_a_separate_run_and_tolerance_0_is_exact(tmp_path):
    """bench --gpu writes a metadata.json into each study (naming the "study"): comparing two
    GPU folders still compares those studies' tables; and --tolerance 0 is exact for every row,
    a method's floor included."""
    rows = [{"method": "arap", "label": "arap[domain=volume]", "upper_third_cc_mm": 0.2}]
    _folder(tmp_path / "old", rows=rows)
    (tmp_path / "old" / "study" / "metadata.json").write_text(json.dumps({"study": "study", "gpu": "Card A"}))
    _folder(tmp_path / "new", rows=[{**rows[0], "upper_third_cc_mm": 0.3}])
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 1 and "upper_third_cc_mm 0.2 -> 0.3" in p.stdout and "not compared" not in p.stdout
    _folder(tmp_path / "near", rows=[{**rows[0], "upper_third_cc_mm": 0.2 * (1 + 1.3e-5)}])
    assert _cli(tmp_path / "old", tmp_path / "near").returncode == 0
    assert _cli(tmp_path / "old", tmp_path / "near", "--tolerance", "0").returncode == 1


def test_a_table_cut_short_is_named_unreadable_not_compared_as_missing_rows(tmp_path):
    _folder(tmp_path / "old")
    _folder(tmp_path / "new")
    table = tmp_path / "new" / "study" / "runs.csv"
    data = table.read_bytes()
    table.write_bytes(data[: len(data) - 20])  # the last row cut in the middle
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 1 and "cut short" in p.stdout, p.stdout


def test_an_old_table_that_cannot_be_read_is_listed_so_a_pass_never_hides_it(tmp_path):
    _folder(tmp_path / "old")
    _folder(tmp_path / "new")
    table = tmp_path / "old" / "study" / "runs.csv"
    table.write_bytes(table.read_bytes()[:-20])
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 1 and "the old one is unreadable (cut short" in p.stdout, p.stdout


def _table(folder, rel, rows, cpu="cpu A"):
    """``rows`` as the table ``rel`` of the results folder ``folder`` (created with its metadata)."""
    if not (folder / "metadata.json").exists():
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "metadata.json").write_text(json.dumps({"cpu": cpu, "cpu_count": 2, "git_sha": "abc"}))
    (folder / rel).parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(folder / rel, index=False)


SOLVE = {"label": "southwell[solver=cg]", "n_vertices": 4000, "status": "ok", "reason": "", "tol": 1e-6,
         "solver_iterations": 50, "solver_residual": 3e-7, "max_volume_error": 1e-12}


def test_iterations_and_residuals_below_tol_that_vary_between_cpus_are_no_regression(tmp_path):
    """50 vs 45 iterations and a residual of 3e-7 vs 5e-7 at tol 1e-6 (the row's own ``tol``):
    the same converged solve on two CPUs. The last line says so, with the counts."""
    _table(tmp_path / "old", "study/runs.csv", [SOLVE])
    _table(tmp_path / "new", "study/runs.csv", [{**SOLVE, "solver_iterations": 45, "solver_residual": 5e-7}], cpu="cpu B")
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 0, p.stdout
    assert p.stdout.splitlines()[-1] == "compare: no regression (1 tables, 1 rows)"


def test_a_tables_tolerance_comes_from_its_studys_config(tmp_path):
    """shot_solve/ladder.csv has no tol column: its solves ran to shot_solve's ``tol`` (1e-6 in
    configs/shot_solve.toml), so AMG residuals that differ in the 7th digit agree, and one
    that rose above the tolerance does not."""
    from lungbench.harness.compare_rules import solver_tolerance

    assert solver_tolerance("shot_solve/ladder.csv", {}) == 1e-6
    assert solver_tolerance("gpu/shot_solve/gpu.csv", {}) == 1e-6
    assert solver_tolerance("convergence/solvers.csv", {}) == 1e-10
    assert solver_tolerance("study/runs.csv", {"param_tol": 1e-8}) == 1e-8
    assert solver_tolerance("study/runs.csv", {}) is None
    row = {"n_vertices": 16000, "device": "host", "solver": "amg", "cycle": "V", "status": "ok",
           "iterations": 12.0, "residual": 1.207569084726856e-07}
    _table(tmp_path / "old", "shot_solve/ladder.csv", [row])
    _table(tmp_path / "new", "shot_solve/ladder.csv", [{**row, "iterations": 13.0, "residual": 1.2045383e-07}])
    assert _cli(tmp_path / "old", tmp_path / "new").returncode == 0
    _table(tmp_path / "worse", "shot_solve/ladder.csv", [{**row, "residual": 2e-6}])
    p = _cli(tmp_path / "old", tmp_path / "worse")
    assert p.returncode == 1 and "residual 1.20757e-07 -> 2e-06" in p.stdout, p.stdout


def test_real_changes_are_regressions_whatever_the_cpu_rules(tmp_path):
    """A volume error 1e-12 -> 1e-3, a status ok -> degraded, 50 -> 100 iterations and a residual
    above the tolerance are each a regression, and the last line counts them."""
    _table(tmp_path / "old", "study/runs.csv", [SOLVE, {**SOLVE, "n_vertices": 1000}])
    changed = [{**SOLVE, "max_volume_error": 1e-3, "solver_iterations": 100, "solver_residual": 2e-6},
               {**SOLVE, "n_vertices": 1000, "status": "degraded", "reason": "2 flipped triangles"}]
    _table(tmp_path / "new", "study/runs.csv", changed)
    r = compare_folders(tmp_path / "old", tmp_path / "new")
    assert sorted(r.changed) == sorted([
        "study/runs.csv: label=southwell[solver=cg], n_vertices=4000, tol=1e-06: solver_iterations 50 -> 100",
        "study/runs.csv: label=southwell[solver=cg], n_vertices=4000, tol=1e-06: solver_residual 3e-07 -> 2e-06",
        "study/runs.csv: label=southwell[solver=cg], n_vertices=4000, tol=1e-06: max_volume_error 1e-12 -> 0.001"])
    assert r.failures == ["study/runs.csv: label=southwell[solver=cg], n_vertices=1000, tol=1e-06: degraded (2 flipped triangles)"]
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 1 and p.stdout.splitlines()[-1] == "compare: 4 regression(s) (1 tables, 2 rows)"


def test_a_table_is_missing_only_if_bench_writes_it(tmp_path):
    """viewer_frame_times.csv (written at the top of results/ by the browser check, not by
    bench) absent from NEW is named, not missing; a study's table absent from NEW is missing."""
    from lungbench.harness.compare import bench_writes

    assert not bench_writes("viewer_frame_times.csv") and not bench_writes("gpu/notes.csv")
    assert bench_writes("accuracy/frames.csv") and bench_writes("gpu/scaling/solve.csv")
    _table(tmp_path / "old", "study/runs.csv", [SOLVE])
    _table(tmp_path / "old", "viewer_frame_times.csv", [{"mesh": "phantom:255", "frame_ms": 16.7}])
    _table(tmp_path / "new", "study/runs.csv", [SOLVE])
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 0 and "not compared: viewer_frame_times.csv (in OLD only; bench does not write it)" in p.stdout
    _table(tmp_path / "old", "study/other.csv", [SOLVE])
    p = _cli(tmp_path / "old", tmp_path / "new")
    assert p.returncode == 1 and "MISSING     table study/other.csv" in p.stdout, p.stdout


def test_timings_within_the_measured_noise_pass_and_concurrent_tables_are_not_timed(tmp_path):
    """Same machine: x1.66 (the noise measured between two idle runs) is not listed, x2.5 is a
    regression; the accuracy tables' times (measured beside another worker) are not compared."""
    import json

    import pandas as pd

    from lungbench.harness.compare import compare_folders
    from lungbench.harness.compare_rules import FACTOR

    assert 1.66 < FACTOR < 2.5
    for side, scale in (("old", 1.0), ("new", None)):
        for study, table in (("scaling", "ladder.csv"), ("accuracy", "summary.csv")):
            folder = tmp_path / side / study
            folder.mkdir(parents=True, exist_ok=True)
            rows = [{"label": "fem", "n_vertices": 255, "status": "ok", "prepare_s": 0.045},
                    {"label": "mass_spring", "n_vertices": 1000, "status": "ok", "prepare_s": 0.35}]
            if side == "new":
                rows[0]["prepare_s"], rows[1]["prepare_s"] = 0.075, 0.35 * 2.5
            pd.DataFrame(rows).to_csv(folder / table, index=False)
        (tmp_path / side / "metadata.json").write_text(json.dumps({"cpu": "same", "cpu_count": 2, "gpu": ""}))
    result = compare_folders(tmp_path / "old", tmp_path / "new")
    assert [s.split(":")[0] for s in result.slower] == ["scaling/ladder.csv"]
    assert "prepare_s 0.35 -> 0.875 (x2.50)" in result.slower[0] and result.regressions == 1
