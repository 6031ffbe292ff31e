"""The V-cycle PCG replayed as a CUDA graph (`lungbench.numerics.kernels.pcg_graph_cupy`) against
the direct solve and the eager device solve, in float64 and mixed precision; its byte count
against the matrices it reads. Needs CuPy and a CUDA device (skipped otherwise)."""
import numpy as np
import pytest

from helpers.devices import cupy_module

cp, pytestmark = cupy_module()


def _shot_system(n=16000, one_minus_rho=1e-5):
    from lungbench.geometry.loading import load_mesh
    from lungbench.numerics.shooting.system import symmetrized_system, transfer_matrix
    from lungbench.physiology import scenarios

    mesh = load_mesh(f"phantom:{n}")
    S = scenarios.get("upright").fields(mesh).initial_strain
    E = transfer_matrix(mesh.adjacency, S, 1 - one_minus_rho)
    K, t = symmetrized_system(E, S, mesh.adjacency)
    return mesh, S, E, K, t


@pytest.mark.parametrize("precision", ["float64", "mixed"])
@pytest.mark.parametrize("per_graph", [1, 4])
def test_the_graphed_shot_solve_matches_the_direct_solve_and_the_eager_count(precision, per_graph):
    from lungbench.numerics import amg, amg_shot
    from lungbench.numerics.kernels.pcg_graph_cupy import GraphedPcg
    from lungbench.numerics.shooting.solvers import solve_direct

    mesh, S, E, K, t = _shot_system()
    h = amg.AmgHierarchy(K, device="cuda:0")
    eager = amg_shot.pcg_shot(h, None, t, E, tol=1e-8, cycle="V")
    solver = GraphedPcg(h, precision=precision, per_graph=per_graph)
    first = amg_shot.pcg_shot_graphed(solver, t, E, tol=1e-8)  # records the graph
    again = amg_shot.pcg_shot_graphed(solver, t, E, tol=1e-8)  # replays it
    exact = solve_direct(E, strain=S, adjacency=mesh.adjacency).shot
    for got in (first, again):  # the residual is checked on the host in float64; the error follows (as the eager test's)
        assert got.residual <= 1e-8
        assert np.abs(got.shot - exact).max() / np.abs(exact).max() < 1e-8 / 1e-5
    # the count stops where the device's test first held, whatever the graph's length
    assert np.array_equal(first.shot, again.shot) and first.iterations == again.iterations
    assert abs(first.iterations - eager.iterations) <= (1 if precision == "float64" else 3)


def test_the_graph_reads_a_third_fewer_matrix_bytes_in_mixed_precision():
    """float32 values save 4 bytes an entry of every V-cycle matrix step (sweeps, residual,
    restriction, prolongation), and nothing of CG's own float64 product."""
    from lungbench.numerics import amg
    from lungbench.numerics.kernels.pcg_graph_cupy import GraphedPcg

    K = _shot_system(4000)[3]
    h = amg.AmgHierarchy(K, device="cuda:0", sweeps=2)
    full, mixed = GraphedPcg(h).bytes_per_iteration(), GraphedPcg(h, precision="mixed").bytes_per_iteration()
    steps = 2 * h.sweeps - 1 + 1  # the sweeps (the first is a scaling) and the residual
    saved = sum(4 * (steps * lev.A.nnz + lev.R.nnz + lev.P.nnz) for lev in h.levels[:-1])
    assert full - mixed == saved
    assert full > 3 * 12 * K.nnz  # at least CG's product and the finest level's four steps, 12 bytes an entry


def test_the_graph_check_passes_in_a_child_process():
    from lungbench.numerics.kernels import csr_cupy, pcg_graph_cupy

    assert csr_cupy.check_in_child(module=pcg_graph_cupy.__name__, what="the graphed PCG") is None


def test_bad_arguments_say_what_to_give():
    from lungbench.numerics import amg
    from lungbench.numerics.kernels.pcg_graph_cupy import GraphedPcg

    K = _shot_system(1000)[3]
    with pytest.raises(ValueError, match="GraphedPcg needs a hierarchy on a CUDA device"):
        GraphedPcg(amg.AmgHierarchy(K))
    h = amg.AmgHierarchy(K, device="cuda:0")
    with pytest.raises(ValueError, match="unknown precision 'half'; valid: float64, mixed"):
        GraphedPcg(h, precision="half")
    with pytest.raises(ValueError, match="per_graph = 0"):
        GraphedPcg(h, per_graph=0)
    with pytest.raises(ValueError, match="sweeps = 0: at least one Jacobi sweep"):
        GraphedPcg(h, sweeps=0)


def test_one_sweep_a_side_still_solves_to_the_direct_solve():
    from lungbench.numerics import amg, amg_shot
    from lungbench.numerics.kernels.pcg_graph_cupy import GraphedPcg
    from lungbench.numerics.shooting.solvers import solve_direct

    mesh, S, E, K, t = _shot_system()
    h = amg.AmgHierarchy(K, device="cuda:0")
    two = amg_shot.pcg_shot_graphed(GraphedPcg(h, precision="mixed"), t, E, tol=1e-8)
    one = amg_shot.pcg_shot_graphed(GraphedPcg(h, precision="mixed", sweeps=1), t, E, tol=1e-8)
    exact = solve_direct(E, strain=S, adjacency=mesh.adjacency).shot
    assert one.residual <= 1e-8 and np.abs(one.shot - exact).max() / np.abs(exact).max() < 1e-8 / 1e-5
    assert one.iterations > two.iterations  # a weaker smoother: more iterations, each cheaper
