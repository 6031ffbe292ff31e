"""The fused CSR kernels of the device AMG cycle (CuPy) against SciPy, and the device AMG solve
against the direct solve, fused and unfused. Needs CuPy and a CUDA device (skipped otherwise)."""
import numpy as np
import pytest
import scipy.sparse as sp

from helpers.devices import cupy_module

cp, pytestmark = cupy_module()


def _random_csr(n, m, density, seed):
    rng = np.random.default_rng(seed)
    M = sp.random(n, m, density=density, random_state=rng, format="csr")
    M.sum_duplicates()
    return M


@pytest.mark.parametrize("kernel", ["thread", "warp", None])
@pytest.mark.parametrize("shape, density", [((1000, 1000), 0.01), ((300, 2000), 0.05), ((2000, 300), 0.01),
                                            ((1, 1), 1.0), ((500, 500), 0.0)])
def test_each_fused_step_matches_scipy(shape, density, kernel):
    from lungbench.numerics.kernels.csr_cupy import FusedCsr

    M = _random_csr(*shape, density=density, seed=3)
    rng = np.random.default_rng(4)
    x, b, w = rng.normal(size=shape[1]), rng.normal(size=shape[0]), rng.normal(size=shape[0])
    F = FusedCsr(M, kernel=kernel)
    assert F.kernel == kernel or (kernel is None and F.kernel == ("warp" if M.nnz > 12 * shape[0] else "thread"))
    xd, bd, wd = cp.asarray(x), cp.asarray(b), cp.asarray(w)
    np.testing.assert_allclose(cp.asnumpy(F @ xd), M @ x, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(cp.asnumpy(F.residual(xd, bd)), b - M @ x, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(cp.asnumpy(F.add_product(bd, xd)), b + M @ x, rtol=1e-13, atol=1e-13)
    if shape[0] == shape[1]:
        np.testing.assert_allclose(cp.asnumpy(F.sweep(xd, bd, wd)), x + w * (b - M @ x), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("cycle", ["K", "V"])
def test_the_device_amg_solve_matches_the_direct_solve(fused, cycle):
    from lungbench.geometry.loading import load_mesh
    from lungbench.numerics import amg, amg_shot
    from lungbench.numerics.shooting.solvers import solve_direct
    from lungbench.numerics.shooting.system import symmetrized_system, transfer_matrix
    from lungbench.physiology import scenarios

    mesh = load_mesh("phantom:16000")
    S = scenarios.get("upright").fields(mesh).initial_strain
    E = transfer_matrix(mesh.adjacency, S, 1 - 1e-5)
    K, t = symmetrized_system(E, S, mesh.adjacency)
    built = amg.AmgHierarchy(K, device="cuda:0", fused=fused)
    assert built.fused == fused
    h = built.with_fused(not fused).with_fused(fused)  # a round trip between the forms keeps the levels
    assert h.fused == fused and [lev.A.shape for lev in h.levels] == [lev.A.shape for lev in built.levels]
    got = amg_shot.pcg_shot(h, K, t, E, tol=1e-8, cycle=cycle)
    on_host = amg.AmgHierarchy(K)
    on_host.host_decisions = False  # the K-cycle in the form a device runs
    host = amg_shot.pcg_shot(on_host, K, t, E, tol=1e-8, cycle=cycle)
    ref = solve_direct(E, strain=S, adjacency=mesh.adjacency)
    assert got.residual <= 1e-8
    assert np.abs(got.shot - ref.shot).max() / np.abs(ref.shot).max() < 1e-8 / 1e-5
    # the device runs the host's cycle (the same form): the counts differ by rounding at most
    assert abs(got.iterations - host.iterations) <= 1
