"""Fused CSR kernels for the AMG cycle on a CUDA device (CuPy raw kernels).

A Jacobi sweep written with array operations, ``x + w * (b - A @ x)``, is four kernels on a
device: cuSPARSE's SpMV (with its descriptor and buffer set-up on every call) and three vector
passes, each reading and writing whole vectors. `FusedCsr` does each step of a cycle in one
pass over the matrix, a thread a row (a warp a row where rows are long, as in the
restrictions): the product ``A x``, the residual ``b − A x``, the sweep
``x + w ⊙ (b − A x)`` and the prolongation ``base + A x``. A row sums in a fixed order (in
index order by one thread; or lane by lane, then a fixed shuffle tree, by one warp), so a result
repeats bit for bit.
"""
from __future__ import annotations

_SOURCE = r"""
extern "C" __global__ void csr_fused(const int n, const int* __restrict__ indptr, const int* __restrict__ indices,
                                     const double* __restrict__ data, const double* __restrict__ x,
                                     const double* __restrict__ b, const double* __restrict__ w,
                                     double* __restrict__ out, const int mode) {
    const int i = blockDim.x * blockIdx.x + threadIdx.x;
    if (i >= n) return;
    double ax = 0.0;
    for (int e = indptr[i]; e < indptr[i + 1]; ++e) ax += data[e] * x[indices[e]];
    if (mode == 0) out[i] = ax;                          // A x
    else if (mode == 1) out[i] = b[i] - ax;              // b - A x
    else if (mode == 2) out[i] = x[i] + w[i] * (b[i] - ax);  // a Jacobi sweep
    else out[i] = b[i] + ax;                             // b + A x (a prolongated correction)
}

extern "C" __global__ void csr_fused_warp(const int n, const int* __restrict__ indptr,
                                          const int* __restrict__ indices, const double* __restrict__ data,
                                          const double* __restrict__ x, const double* __restrict__ b,
                                          const double* __restrict__ w, double* __restrict__ out, const int mode) {
    const int lane = threadIdx.x & 31;
    const int i = (int)((blockDim.x * (long long)blockIdx.x + threadIdx.x) >> 5);
    if (i >= n) return;  // the whole warp: one row a warp
    double ax = 0.0;
    for (int e = indptr[i] + lane; e < indptr[i + 1]; e += 32) ax += data[e] * x[indices[e]];
    for (int offset = 16; offset > 0; offset >>= 1) ax += __shfl_down_sync(0xffffffffu, ax, offset);
    if (lane != 0) return;
    if (mode == 0) out[i] = ax;
    else if (mode == 1) out[i] = b[i] - ax;
    else if (mode == 2) out[i] = x[i] + w[i] * (b[i] - ax);
    else out[i] = b[i] + ax;
}
"""
PRODUCT, RESIDUAL, SWEEP, ADD_PRODUCT = range(4)
THREADS = 256
#: rows longer than this on average are summed by a warp each (32 lanes, a fixed-order shuffle
#: sum) instead of a thread each, whose reads of a long row do not coalesce
WARP_ROW_MIN_MEAN = 12.0
#: the two ways of summing a row: a thread a row, a warp a row
KERNELS = ("thread", "warp")
_FUNCTIONS: dict = {}  # kind -> kernel handle (get_function makes a new handle on every call)


def _kernel(kind: str):
    if kind not in _FUNCTIONS:
        import cupy as cp

        module = cp.RawModule(code=_SOURCE)
        _FUNCTIONS.update(thread=module.get_function("csr_fused"), warp=module.get_function("csr_fused_warp"))
    return _FUNCTIONS[kind]


def check_in_child(timeout_s: float = 120.0, module: str = __name__, what: str = "the fused CSR kernels") -> str | None:
    """None when ``python -m module`` (by default this module's check: every fused step against
    SciPy) passes in a separate Python process; else the reason, naming ``what``. A kernel fault
    on a GPU (an illegal address) poisons the CUDA context of its process for good, so a caller
    about to time kernels beside other GPU work checks them here first and keeps its own process
    clean."""
    import subprocess
    import sys

    try:
        done = subprocess.run([sys.executable, "-m", module], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return f"the check of {what} took over {timeout_s:g} s"
    if done.returncode == 0:
        return None
    lines = (done.stderr or done.stdout).strip().splitlines()
    return f"{what} failed their check in a separate process: {lines[-1] if lines else done.returncode}"


def _random_rows(rows: int, cols: int, per_row: int, rng):
    """A CSR matrix of ``per_row`` random entries a row (unsorted columns, as CSR allows)."""
    import numpy as np
    import scipy.sparse as sp

    indptr = np.arange(0, rows * per_row + 1, per_row, dtype=np.int32)
    indices = rng.integers(0, cols, size=rows * per_row, dtype=np.int32)
    return sp.csr_matrix((rng.normal(size=rows * per_row), indices, indptr), shape=(rows, cols))


#: the check's matrices: the thread kernel's short rows and the warp kernel's long ones, small and
#: at the size of a 3 M-vertex shot system (about 7 entries a row; a restriction's 30 or more)
CHECK_CASES = ((3000, 3000, 7), (500, 4000, 40), (4000, 500, 3), (3_000_000, 3_000_000, 7), (100_000, 3_000_000, 40))


def _check() -> None:
    """Each fused step of each kernel against SciPy (``python -m``); a mismatch ends the process
    with one line naming the kernel, the shape and the step."""
    import cupy as cp
    import numpy as np

    rng = np.random.default_rng(0)
    for rows, cols, per_row in CHECK_CASES:
        M = _random_rows(rows, cols, per_row, rng)
        x, b, w = rng.normal(size=cols), rng.normal(size=rows), rng.normal(size=rows)
        xd, bd, wd = cp.asarray(x), cp.asarray(b), cp.asarray(w)
        Mx = M @ x
        for kind in KERNELS:
            F = FusedCsr(M, kernel=kind)
            steps = {"product": (F @ xd, Mx), "residual": (F.residual(xd, bd), b - Mx),
                     "add_product": (F.add_product(bd, xd), b + Mx)}
            if rows == cols:
                steps["sweep"] = (F.sweep(xd, bd, wd), x + w * (b - Mx))
            for step, (got, want) in steps.items():
                error = float(np.abs(cp.asnumpy(got) - want).max() / max(np.abs(want).max(), 1.0))
                if not error <= 1e-12:
                    raise SystemExit(f"the {kind} kernel's {step} on a {rows}x{cols} matrix is off SciPy's by "
                                     f"{error:.3g} (relative)")
    cp.cuda.Device().synchronize()


class FusedCsr:
    """A CSR matrix on the current CuPy device whose cycle steps are one kernel each.

    ``M`` is a SciPy or CuPy CSR matrix (float64 values; int32 indices on the device).
    ``M @ x`` works as for a CuPy matrix, so CG's product uses the same kernel. ``kernel``:
    ``thread`` (a thread a row) or ``warp`` (a warp a row); None picks by the mean row length
    (`WARP_ROW_MIN_MEAN`). Either sums a row in a fixed order, so results repeat."""

    def __init__(self, M, kernel: str | None = None):
        import cupy as cp
        import cupyx.scipy.sparse as xsp

        M = M if isinstance(M, xsp.csr_matrix) else xsp.csr_matrix(M)
        self.shape = M.shape
        self.nnz = int(M.nnz)
        self.indptr = cp.ascontiguousarray(M.indptr, dtype=cp.int32)
        self.indices = cp.ascontiguousarray(M.indices, dtype=cp.int32)
        self.data = cp.ascontiguousarray(M.data, dtype=cp.float64)
        self._cp = cp
        if kernel is None:
            kernel = "warp" if self.nnz > WARP_ROW_MIN_MEAN * max(self.shape[0], 1) else "thread"
        if kernel not in KERNELS:
            raise ValueError(f"unknown CSR kernel {kernel!r}; valid: {', '.join(KERNELS)}")
        self.kernel = kernel

    def _vector(self, v, length: int, what: str):
        v = self._cp.ascontiguousarray(v, dtype=self._cp.float64)  # a no-op for the cycle's own vectors
        if v.shape != (length,):
            raise ValueError(f"FusedCsr {self.shape}: {what} has shape {v.shape}, expected ({length},)")
        return v

    def _launch(self, mode: int, x, b=None, w=None):
        cp = self._cp
        n = self.shape[0]
        x = self._vector(x, self.shape[1], "x")
        b = None if b is None else self._vector(b, n, "b")
        w = None if w is None else self._vector(w, n, "w")
        out = cp.empty(n, dtype=cp.float64)
        if n:
            threads = n if self.kernel == "thread" else 32 * n
            blocks = (threads + THREADS - 1) // THREADS
            _kernel(self.kernel)((blocks,), (THREADS,), (cp.int32(n), self.indptr, self.indices, self.data, x,
                                                         x if b is None else b, x if w is None else w, out,
                                                         cp.int32(mode)))
        return out

    def to_cupy(self):
        """The same matrix as a CuPy CSR matrix (no copy of its arrays)."""
        import cupyx.scipy.sparse as xsp

        return xsp.csr_matrix((self.data, self.indices, self.indptr), shape=self.shape)

    def __matmul__(self, x):
        return self._launch(PRODUCT, x)

    def residual(self, x, b):
        """``b − A x``."""
        return self._launch(RESIDUAL, x, b)

    def sweep(self, x, b, w):
        """``x + w ⊙ (b − A x)``: one weighted Jacobi sweep (``w`` the scaled inverse diagonal)."""
        return self._launch(SWEEP, x, b, w)

    def add_product(self, base, x):
        """``base + A x``."""
        return self._launch(ADD_PRODUCT, x, base)


if __name__ == "__main__":
    _check()
