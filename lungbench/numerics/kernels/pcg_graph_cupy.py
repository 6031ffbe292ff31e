"""AMG-preconditioned CG with a V-cycle, one whole iteration recorded once as a CUDA graph
(CuPy raw kernels): the shot solve with no Python between its kernels.

`lungbench.numerics.amg.pcg_loop` issues every step of an iteration from Python: CG's product,
the V-cycle's sweeps, residuals, restrictions and prolongations on every level, the vector
updates and three ``float()`` reads of device scalars, each a wait for the device. On the coarse
levels the kernels are tiny, so the device idles while Python launches the next one.
`GraphedPcg` instead

* keeps every vector of the iteration (CG's and each level's) in buffers allocated once, so the
  same kernels with the same pointers can be replayed;
* keeps every scalar on the device: α and β come from fixed-order two-pass reductions
  (a partial sum a block, then one block over the partials), so a result repeats bit for bit;
* fuses CG's vector updates with the stopping test's reduction (``x += αp; r −= αq`` and
  ``max|t·r|`` or ``‖r‖²`` in one pass);
* records one iteration (``per_graph`` of them) as a CUDA graph and replays it, reading one
  device flag after each replay: the iteration that met the test set it, and every later kernel
  of the graph leaves ``x`` and ``r`` as they were, so the answer and the iteration count are the
  ones of stopping there.

``precision="mixed"`` stores the V-cycle's matrices (every level's operator, restriction and
prolongation, the finest level's smoother included) in float32 and sums in float64, with CG's own
product and every vector in float64: the preconditioner is still one fixed linear map, so CG
stays exact and converges to the same float64 residual, while each sweep reads a third fewer
matrix bytes. `bytes_per_iteration` counts what one iteration reads and writes, to set against a
device copy's bandwidth (`copy_bandwidth`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lungbench.numerics.kernels.pcg_graph_source import CSR_SOURCE, VECTOR_SOURCE

THREADS = 256
#: the reductions' first pass: at most this many blocks (a grid-stride loop each), so the second
#: pass is one block over a fixed number of partials
REDUCE_BLOCKS = 1024
#: precisions of the V-cycle's matrices: ``float64`` everywhere, or ``mixed`` (float32 values)
PRECISIONS = ("float64", "mixed")
#: rows longer than this on average are summed by a warp each (as in `csr_cupy`)
WARP_ROW_MIN_MEAN = 12.0

PRODUCT, RESIDUAL, SWEEP, ADD_PRODUCT = range(4)
_MODULES: dict = {}


def _functions() -> dict:
    """The kernels by name, compiled once a process."""
    if not _MODULES:
        import cupy as cp

        source = VECTOR_SOURCE + "".join(CSR_SOURCE.replace("NAME", name).replace("VALUE", value)
                                         for name, value in (("f64", "double"), ("f32", "float")))
        module = cp.RawModule(code=source)
        names = ["scale", "dense_solve", "dot_partial", "cg_alpha", "cg_update", "cg_check", "cg_beta",
                 "cg_first_rz", "cg_direction"]
        names += [f"csr_step{kind}_{v}" for kind in ("", "_warp") for v in ("f64", "f32")]
        _MODULES.update({name: module.get_function(name) for name in names})
    return _MODULES


def _blocks(threads: int) -> int:
    return max(1, (threads + THREADS - 1) // THREADS)


class _DeviceCsr:
    """A CSR matrix on the device in the given value type, stepped by `csr_step*` into a given
    output buffer (no allocation: a graph can replay it)."""

    def __init__(self, M, value: str):
        import cupy as cp

        M = M.to_cupy() if hasattr(M, "to_cupy") else M  # a FusedCsr: its CuPy CSR (no copy)
        self.shape, self.nnz = M.shape, int(M.nnz)  # a SciPy or CuPy CSR matrix
        self.indptr = cp.ascontiguousarray(cp.asarray(M.indptr), dtype=cp.int32)
        self.indices = cp.ascontiguousarray(cp.asarray(M.indices), dtype=cp.int32)
        self.data = cp.ascontiguousarray(cp.asarray(M.data), dtype=cp.float32 if value == "f32" else cp.float64)
        warp = self.nnz > WARP_ROW_MIN_MEAN * max(self.shape[0], 1)
        self.kernel = f"csr_step{'_warp' if warp else ''}_{value}"
        self.threads = 32 * self.shape[0] if warp else self.shape[0]

    def bytes(self) -> int:
        """What one step reads of the matrix: row pointers, column indices, values."""
        return 4 * (self.shape[0] + 1) + (4 + self.data.itemsize) * self.nnz

    def step(self, mode: int, x, out, done, b=None, w=None) -> None:
        import cupy as cp

        n = self.shape[0]
        if n:
            _functions()[self.kernel]((_blocks(self.threads),), (THREADS,),
                                      (cp.int32(n), self.indptr, self.indices, self.data, x,
                                       x if b is None else b, x if w is None else w, out, cp.int32(mode), done))


@dataclass
class GraphedSolve:
    x: object  # the solution on the device (float64)
    iterations: int
    replays: int  # graph launches (each followed by one read of the device's flag)


class GraphedPcg:
    """PCG preconditioned by ``hierarchy``'s V-cycle on its CUDA device, an iteration a CUDA graph.

    ``A``: CG's operator on the device (a `FusedCsr` or CuPy CSR; None: the hierarchy's finest
    operator); ``precision``: of the V-cycle's matrices (`PRECISIONS`); ``per_graph``: iterations
    recorded in one graph (the device's flag is read after each replay); ``sweeps``: Jacobi sweeps
    before and after each coarse correction (None: the hierarchy's; its levels do not depend on them). The graph is recorded on
    the first `solve` and replayed by every later one (the right-hand side is copied into its
    buffer)."""

    def __init__(self, hierarchy, A=None, precision: str = "float64", per_graph: int = 1, sweeps: int | None = None):
        import cupy as cp

        if hierarchy.xp is np:
            raise ValueError("GraphedPcg needs a hierarchy on a CUDA device")
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
        if per_graph < 1:
            raise ValueError(f"per_graph = {per_graph}: at least one iteration a graph")
        self.sweeps = hierarchy.sweeps if sweeps is None else int(sweeps)
        if self.sweeps < 1:
            raise ValueError(f"sweeps = {sweeps}: at least one Jacobi sweep before and after a coarse correction")
        self.precision, self.per_graph = precision, per_graph
        value = "f32" if precision == "mixed" else "f64"
        self.A = _DeviceCsr(hierarchy.levels[0].A if A is None else A, "f64")
        self.levels = []
        for k, lev in enumerate(hierarchy.levels[:-1]):
            n = lev.A.shape[0]
            self.levels.append({
                "A": _DeviceCsr(lev.A, value), "P": _DeviceCsr(lev.P, value), "R": _DeviceCsr(lev.R, value),
                "w": cp.ascontiguousarray(lev.inv_diag_omega, dtype=cp.float64),
                "b": None if k == 0 else cp.zeros(n), "x": [cp.zeros(n), cp.zeros(n)], "res": cp.zeros(n)})
        n_coarse = hierarchy.coarse_inverse.shape[0]
        self.coarse = {"inverse": cp.ascontiguousarray(hierarchy.coarse_inverse, dtype=cp.float64),
                       "b": cp.zeros(n_coarse), "x": cp.zeros(n_coarse)}
        n = self.A.shape[0]
        self.n = n
        self.x, self.r, self.z, self.p, self.q = (cp.zeros(n) for _ in range(5))
        self.t = cp.ones(n)
        self.reduce_blocks = min(REDUCE_BLOCKS, _blocks(n))
        self.partial = cp.zeros(self.reduce_blocks)
        self.scalars = cp.zeros(3)  # rz, alpha, beta
        self.done = cp.zeros(1, dtype=cp.int32)
        self.iterations = cp.zeros(1, dtype=cp.int32)
        self.not_done = cp.zeros(1, dtype=cp.int32)  # the flag of the start, which always runs
        self.limit, self.mode = cp.float64(0.0), cp.int32(0)
        self.stream = cp.cuda.Stream(non_blocking=True)
        self.graph = None

    # -- one V-cycle into preallocated buffers ---------------------------------------------
    def _cycle(self, k: int, b, done) -> object:
        """Run the V-cycle for level k's right-hand side ``b``; returns the buffer holding x."""
        import cupy as cp

        f = _functions()
        if k == len(self.levels):
            c = self.coarse
            n = c["inverse"].shape[0]
            f["dense_solve"]((_blocks(32 * n),), (THREADS,), (cp.int32(n), c["inverse"], b, c["x"], done))
            return c["x"]
        lev = self.levels[k]
        n, (xa, xb) = lev["A"].shape[0], lev["x"]
        f["scale"]((_blocks(n),), (THREADS,), (cp.int32(n), lev["w"], b, xa, done))
        cur, other = xa, xb
        for _ in range(self.sweeps - 1):
            lev["A"].step(SWEEP, cur, other, done, b, lev["w"])
            cur, other = other, cur
        lev["A"].step(RESIDUAL, cur, lev["res"], done, b)
        coarse_b = self.coarse["b"] if k + 1 == len(self.levels) else self.levels[k + 1]["b"]
        lev["R"].step(PRODUCT, lev["res"], coarse_b, done)
        coarse_x = self._cycle(k + 1, coarse_b, done)
        lev["P"].step(ADD_PRODUCT, coarse_x, other, done, b=cur)
        cur, other = other, cur
        for _ in range(self.sweeps):
            lev["A"].step(SWEEP, cur, other, done, b, lev["w"])
            cur, other = other, cur
        return cur

    # -- CG --------------------------------------------------------------------------------
    def _dot(self, a, b, done) -> None:
        import cupy as cp

        _functions()["dot_partial"]((self.reduce_blocks,), (THREADS,), (cp.int32(self.n), a, b, self.partial, done))

    def _start(self) -> None:
        """x = 0, r = b (already there), z = M r, p = z, rz = r·z; done = 0, iterations = 0."""
        import cupy as cp

        f, nd = _functions(), self.not_done
        self.x.fill(0.0)
        self.done.fill(0)
        self.iterations.fill(0)
        z = self._cycle(0, self.r, nd)  # the same buffer every cycle (the sweeps' ping-pong is fixed)
        cp.copyto(self.p, z)
        self._dot(self.r, z, nd)
        f["cg_first_rz"]((1,), (THREADS,), (cp.int32(self.reduce_blocks), self.partial, self.scalars))

    def _iteration(self) -> None:
        import cupy as cp

        f, done, blocks = _functions(), self.done, cp.int32(self.reduce_blocks)
        self.A.step(PRODUCT, self.p, self.q, done)
        self._dot(self.p, self.q, done)
        f["cg_alpha"]((1,), (THREADS,), (blocks, self.partial, self.scalars, done))
        f["cg_update"]((self.reduce_blocks,), (THREADS,), (cp.int32(self.n), self.scalars, self.x, self.p, self.r,
                                                           self.q, self.t, self.partial, self.mode, done))
        f["cg_check"]((1,), (THREADS,), (blocks, self.partial, self.limit, self.mode, done, self.iterations))
        z = self._cycle(0, self.r, done)
        self._dot(self.r, z, done)
        f["cg_beta"]((1,), (THREADS,), (blocks, self.partial, self.scalars, done))
        f["cg_direction"]((_blocks(self.n),), (THREADS,), (cp.int32(self.n), self.scalars, z, self.p, done))

    def _record(self) -> None:
        with self.stream:
            self.stream.begin_capture()
            for _ in range(self.per_graph):
                self._iteration()
            self.graph = self.stream.end_capture()

    def solve(self, b, limit: float, max_iterations: int, scale=None) -> GraphedSolve:
        """CG from 0 on ``A x = b`` until ``max|scale · r| ≤ limit`` (``scale`` given: the shot
        system's test) or ``‖r‖₂ ≤ limit`` (None), at most ``max_iterations`` (rounded up to
        whole graphs). ``b`` and ``scale`` are device arrays of the operator's size."""
        import cupy as cp

        mode = 0 if scale is not None else 1
        limit = float(limit) if mode == 0 else float(limit) ** 2  # mode 1 sums r²
        if self.graph is None or (float(self.limit), int(self.mode)) != (limit, mode):
            self.limit, self.mode, self.graph = cp.float64(limit), cp.int32(mode), None
        with self.stream:
            cp.copyto(self.r, cp.asarray(b, dtype=cp.float64))
            if scale is not None:
                cp.copyto(self.t, cp.asarray(scale, dtype=cp.float64))
            self._start()
            if self.graph is None:
                self._record()
            replays = 0
            while replays * self.per_graph < max_iterations:
                self.graph.launch(self.stream)
                replays += 1
                if int(self.done.get(stream=self.stream)[0]):
                    break
            iterations = int(self.iterations.get(stream=self.stream)[0])
        return GraphedSolve(self.x, iterations, replays)

    def bytes_per_iteration(self) -> int:
        """What one iteration reads and writes: each matrix step's matrix and vectors (8 bytes an
        entry), the dense coarse solve, CG's dots and updates; the reductions' partials left out."""
        def vectors(n: int, count: int) -> int:
            return 8 * n * count

        total = self.A.bytes() + vectors(self.n, 2)  # q = A p: reads p, writes q (x's reuse not counted)
        total += 2 * vectors(self.n, 2) + vectors(self.n, 7)  # two dots; the update: x, p, r, q, t read, x, r written
        total += vectors(self.n, 3)  # p = z + βp
        for k, lev in enumerate(self.levels):
            n = lev["A"].shape[0]
            total += vectors(n, 3)  # x = w b
            sweep = lev["A"].bytes() + vectors(n, 4)  # x, b, w read; out written
            total += (2 * self.sweeps - 1) * sweep
            total += lev["A"].bytes() + vectors(n, 3)  # the residual
            total += lev["R"].bytes() + vectors(n, 1) + vectors(lev["R"].shape[0], 1)
            total += lev["P"].bytes() + vectors(lev["P"].shape[1], 1) + vectors(n, 2)
        nc = self.coarse["inverse"].shape[0]
        total += 8 * nc * nc + vectors(nc, 2)
        return int(total)


def copy_bandwidth(megabytes: int = 1024, repeats: int = 10) -> float:
    """A device-to-device copy's bandwidth in bytes a second (read + write), best of ``repeats``,
    on the current device: the yardstick of a bandwidth-bound kernel."""
    import cupy as cp

    n = megabytes * 2 ** 20 // 8
    a, b = cp.ones(n), cp.empty(n)
    cp.copyto(b, a)
    best = np.inf
    start, stop = cp.cuda.Event(), cp.cuda.Event()
    for _ in range(repeats):
        start.record()
        cp.copyto(b, a)
        stop.record()
        stop.synchronize()
        best = min(best, cp.cuda.get_elapsed_time(start, stop) / 1000.0)
    return 2.0 * 8 * n / best


def _check() -> None:
    """A small SPD system solved by the graph (both precisions) against SciPy's direct solve
    (``python -m``); a mismatch ends the process with one line."""
    import cupy as cp
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from lungbench.numerics.amg import AmgHierarchy

    n = 20_000
    rng = np.random.default_rng(1)
    L = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n), format="csr")
    K = (L + sp.identity(n) * 1e-3).tocsr()
    b = rng.normal(size=n)
    want = spla.spsolve(K.tocsc(), b)
    hierarchy = AmgHierarchy(K, device="cuda")
    for precision in PRECISIONS:
        solver = GraphedPcg(hierarchy, precision=precision)
        for _ in range(2):  # the recording, then a replay
            got = solver.solve(cp.asarray(b), 1e-10 * np.linalg.norm(b), 1000)
            error = float(np.abs(cp.asnumpy(got.x) - want).max() / np.abs(want).max())
            if not error <= 1e-7:
                raise SystemExit(f"the graphed PCG ({precision}) is off SciPy's direct solve by {error:.3g} "
                                 f"after {got.iterations} iterations")
    cp.cuda.Device().synchronize()


if __name__ == "__main__":
    _check()
