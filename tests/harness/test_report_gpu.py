"""The GPU part of the report names the card of the run behind each study (bench --gpu writes a
``metadata.json`` into each study it ran, so studies of different runs can sit side by side)."""
import json

import pandas as pd

from lungbench.harness.report.markdown import write_report


def _solve_rows():
    rows = []
    for kind, one_minus in (("fixed", 0.1), ("physical", 1.6e-5)):
        for solver, its, seconds in (("amg", 30, 0.09), ("warp_cg", 2760, 0.66), ("cupy_cg", 2742, 1.03)):
            rows.append({"n_vertices": 3_000_000, "rho_mode": kind, "rho": 1 - one_minus, "one_minus_rho": one_minus,
                         "device": "cuda:0", "solver": solver, "status": "ok", "iterations": its,
                         "setup_s": 9.0 if solver == "amg" else 0.0, "seconds": seconds, "residual": 3e-7,
                         "levels": 5 if solver == "amg" else float("nan")})
    return pd.DataFrame(rows)


def test_each_gpu_study_names_the_card_of_its_own_run(tmp_path):
    results = tmp_path / "results"
    gpu = results / "gpu"
    (gpu / "shot_solve").mkdir(parents=True)
    (results / "metadata.json").write_text(json.dumps({"smoke": False, "git_sha": "cpu-run"}))
    (gpu / "metadata.json").write_text(json.dumps({"gpu_run": True, "gpu": "Card A", "git_sha": "old"}))
    _solve_rows().to_csv(gpu / "shot_solve" / "gpu.csv", index=False)
    write_report(results)
    text = (results / "REPORT.md").read_text()
    # a table without a kernels column predates the fused kernels: its AMG ran CuPy's operations
    assert "# GPU runs (Card A)" in text and "on Card A: AMG-CG, V-cycle (CuPy's operations), 90.0 ms" in text
    assert "Run: **" not in text
    # the same table from another run, on another card: named in its section and in the heading
    (gpu / "shot_solve" / "metadata.json").write_text(json.dumps({"gpu_run": True, "gpu": "Card B", "git_sha": "new",
                                                                   "cpu_count": 16, "cpu": "Xeon", "started": "today"}))
    write_report(results)
    text = (results / "REPORT.md").read_text()
    assert "# GPU runs (Card B)" in text  # every study with rows came from Card B's run
    assert "Run: **Card B**, 16-core `Xeon` host, git new, started today." in text
    assert "on Card B: AMG-CG, V-cycle (CuPy's operations), 90.0 ms" in text
    assert "Card A" not in text.split("# GPU runs")[1].split("From `gpu/`")[0]
    # the fused kernels and CuPy's operations side by side, each named, against the same CGs
    rows = _solve_rows().assign(kernels="cupy", cycle="V")
    fused = rows[rows.solver == "amg"].assign(kernels="fused", seconds=0.03)
    pd.concat([rows, fused]).to_csv(gpu / "shot_solve" / "gpu.csv", index=False)
    write_report(results)
    text = (results / "REPORT.md").read_text()
    assert "physical ρ (1 − ρ = 1.6e-05) on Card B: AMG-CG, V-cycle (fused kernels), 30.0 ms" in text
    assert "warp cg 660.0 ms (22.0× AMG)" in text  # the same run's CGs against the fused form
    assert "AMG-CG, V-cycle (CuPy's operations), 90.0 ms" in text and "warp cg 660.0 ms (7.3× AMG)" in text
    # the graph forms first, each with its bytes an iteration against the copy bandwidth of the run
    amg = rows[rows.solver == "amg"]
    graphs = [amg.assign(kernels=k, per_graph=p, seconds=sec, bytes_per_iteration=b, copy_GBps=3000.0,
                         bandwidth_fraction=b * 30 / sec / 3e12)
              for k, p, sec, b in (("graph", 1, 0.02, 1.8e9), ("graph-mixed", 1, 0.015, 1.4e9), ("graph", 5, 0.019, 1.8e9))]
    graphs.append(amg.assign(kernels="graph-mixed", per_graph=1, sweeps=1, seconds=0.017, bytes_per_iteration=1.0e9,
                             copy_GBps=3000.0, bandwidth_fraction=1.0e9 * 41 / 0.017 / 3e12, iterations=41))
    pd.concat([rows, fused, *graphs]).to_csv(gpu / "shot_solve" / "gpu.csv", index=False)
    write_report(results)
    text = (results / "REPORT.md").read_text()
    line = "physical ρ (1 − ρ = 1.6e-05) on Card B: AMG-CG, V-cycle (a CUDA graph, float32 matrices in the cycle), 15.0 ms"
    assert line in text and "1.40 GB an iteration, 93 % of the copy bandwidth" in text  # 1.4e9 * 30 / 0.015 / 3e12
    assert "V-cycle (a CUDA graph, float64), 20.0 ms" in text and "V-cycle (a CUDA graph, float64), 5 iterations a replay, 19.0 ms" in text
    assert text.index("float32 matrices in the cycle), 15.0 ms") < text.index("float64), 20.0 ms") < text.index("V-cycle (fused kernels), 30.0 ms")
    assert "a device copy's bandwidth measured in the same run: 3000 GB/s" in text
    assert "V-cycle (a CUDA graph, float32 matrices in the cycle), 1 sweep a side, 17.0 ms (41 iterations" in text
    from lungbench.experiments.shot_solve import solver_labels

    labels = set(solver_labels(pd.read_csv(gpu / "shot_solve" / "gpu.csv"), device=True))
    assert {"amg-V (graph, mixed)", "amg-V (graph, mixed, 1 sweep)", "amg-V (graph, 5 a replay)"} <= labels


def test_the_gpu_solve_table_says_jacobi_counts_are_checked_in_batches(tmp_path):
    """On CUDA, Jacobi and Parallel Southwell check convergence between graph replays: the table
    shows how often, and the text says the counts may run past convergence by that much."""
    from lungbench.experiments import scaling

    rows = pd.DataFrame([{"n_vertices": 3_000_000, "rho": 0.9, "one_minus_rho": 0.1, "physical_rho": False,
                          "device": "cuda:0", "solver": solver, "status": "ok", "iterations": its, "work": its * 7,
                          "seconds": 0.02, "residual": 5e-7, "timed": "solve only", "checked_every": every}
                         for solver, its, every in (("jacobi", 144, 16), ("parallel", 2736, 16), ("cg", 40, 10))])
    from lungbench.harness.io.results import write_table

    def solve_text(table):
        write_table(tmp_path / "gpu" / "scaling" / "solve.csv", table)
        return scaling.report_gpu(tmp_path / "gpu" / "scaling", tmp_path, "Card A").split("### The shot solve")[1]

    text = solve_text(rows)
    assert "checked_every" in text.split("\n")[2]  # the table's header
    assert "(jacobi every 16; parallel every 16; cg every 10: Jacobi" in text and "past convergence" in text
    text = solve_text(rows.assign(checked_every=1))
    assert "past convergence" not in text
