"""The CUDA source of `lungbench.numerics.kernels.pcg_graph_cupy`'s kernels (compiled by CuPy's
NVRTC on first use): each CSR step of the V-cycle (a thread or a warp a row, float64 or float32
values, float64 sums), and CG's vector steps with their fixed-order two-pass reductions. Every
kernel returns at once when the device's ``done`` flag is set, so the iterations of a graph
replayed after the stopping test held leave the solution as it was."""

#: the CSR steps, one kernel per value type (NAME, VALUE replaced: f64/double, f32/float)
CSR_SOURCE = r"""
extern "C" __global__ void csr_step_NAME(const int n, const int* __restrict__ indptr, const int* __restrict__ indices,
                                         const VALUE* __restrict__ data, const double* __restrict__ x,
                                         const double* __restrict__ b, const double* __restrict__ w,
                                         double* __restrict__ out, const int mode, const int* __restrict__ done) {
    if (*done) return;
    const int i = blockDim.x * blockIdx.x + threadIdx.x;
    if (i >= n) return;
    double ax = 0.0;
    for (int e = indptr[i]; e < indptr[i + 1]; ++e) ax += (double)data[e] * x[indices[e]];
    if (mode == 0) out[i] = ax;
    else if (mode == 1) out[i] = b[i] - ax;
    else if (mode == 2) out[i] = x[i] + w[i] * (b[i] - ax);
    else out[i] = b[i] + ax;
}

extern "C" __global__ void csr_step_warp_NAME(const int n, const int* __restrict__ indptr,
                                              const int* __restrict__ indices, const VALUE* __restrict__ data,
                                              const double* __restrict__ x, const double* __restrict__ b,
                                              const double* __restrict__ w, double* __restrict__ out, const int mode,
                                              const int* __restrict__ done) {
    if (*done) return;
    const int lane = threadIdx.x & 31;
    const int i = (int)((blockDim.x * (long long)blockIdx.x + threadIdx.x) >> 5);
    if (i >= n) return;
    double ax = 0.0;
    for (int e = indptr[i] + lane; e < indptr[i + 1]; e += 32) ax += (double)data[e] * x[indices[e]];
    for (int offset = 16; offset > 0; offset >>= 1) ax += __shfl_down_sync(0xffffffffu, ax, offset);
    if (lane != 0) return;
    if (mode == 0) out[i] = ax;
    else if (mode == 1) out[i] = b[i] - ax;
    else if (mode == 2) out[i] = x[i] + w[i] * (b[i] - ax);
    else out[i] = b[i] + ax;
}
"""

#: the vector steps and CG's scalars (fixed-order reductions)
VECTOR_SOURCE = r"""
#define THREADS 256

__device__ double block_sum(double v, double* shared) {  // a fixed tree: the same order every time
    shared[threadIdx.x] = v;
    __syncthreads();
    for (int s = THREADS / 2; s > 0; s >>= 1) {
        if (threadIdx.x < s) shared[threadIdx.x] += shared[threadIdx.x + s];
        __syncthreads();
    }
    return shared[0];
}

__device__ double block_max(double v, double* shared) {
    shared[threadIdx.x] = v;
    __syncthreads();
    for (int s = THREADS / 2; s > 0; s >>= 1) {
        if (threadIdx.x < s) shared[threadIdx.x] = fmax(shared[threadIdx.x], shared[threadIdx.x + s]);
        __syncthreads();
    }
    return shared[0];
}

__device__ double sum_of_partials(const int blocks, const double* __restrict__ partial, double* shared) {
    double s = 0.0;  // one block: a strided sum a thread, then the fixed tree
    for (int k = threadIdx.x; k < blocks; k += THREADS) s += partial[k];
    return block_sum(s, shared);
}

extern "C" __global__ void scale(const int n, const double* __restrict__ w, const double* __restrict__ b,
                                 double* __restrict__ out, const int* __restrict__ done) {
    if (*done) return;
    const int i = blockDim.x * blockIdx.x + threadIdx.x;
    if (i < n) out[i] = w[i] * b[i];
}

// out = inverse @ b for the coarsest level's dense inverse: a warp a row, a fixed shuffle tree
extern "C" __global__ void dense_solve(const int n, const double* __restrict__ inverse, const double* __restrict__ b,
                                       double* __restrict__ out, const int* __restrict__ done) {
    if (*done) return;
    const int lane = threadIdx.x & 31;
    const int i = (int)((blockDim.x * (long long)blockIdx.x + threadIdx.x) >> 5);
    if (i >= n) return;
    double s = 0.0;
    for (int j = lane; j < n; j += 32) s += inverse[(long long)i * n + j] * b[j];
    for (int offset = 16; offset > 0; offset >>= 1) s += __shfl_down_sync(0xffffffffu, s, offset);
    if (lane == 0) out[i] = s;
}

// the first pass of a dot product a . b: one partial sum a block
extern "C" __global__ void dot_partial(const int n, const double* __restrict__ a, const double* __restrict__ b,
                                       double* __restrict__ partial, const int* __restrict__ done) {
    __shared__ double shared[THREADS];
    if (*done) return;
    double s = 0.0;
    for (int i = blockDim.x * blockIdx.x + threadIdx.x; i < n; i += blockDim.x * gridDim.x) s += a[i] * b[i];
    s = block_sum(s, shared);
    if (threadIdx.x == 0) partial[blockIdx.x] = s;
}

// alpha = rz / (p . q), from the partial sums of p . q (one block)
extern "C" __global__ void cg_alpha(const int blocks, const double* __restrict__ partial, double* scalars,
                                    const int* __restrict__ done) {
    __shared__ double shared[THREADS];
    if (*done) return;
    const double s = sum_of_partials(blocks, partial, shared);
    if (threadIdx.x == 0) scalars[1] = scalars[0] / s;  // scalars: rz, alpha, beta
}

// x += alpha p; r -= alpha q; and the stopping test's partial: max|t r| (mode 0) or sum r^2 (mode 1)
extern "C" __global__ void cg_update(const int n, const double* __restrict__ scalars, double* __restrict__ x,
                                     const double* __restrict__ p, double* __restrict__ r,
                                     const double* __restrict__ q, const double* __restrict__ t,
                                     double* __restrict__ partial, const int mode, const int* __restrict__ done) {
    __shared__ double shared[THREADS];
    if (*done) return;
    const double alpha = scalars[1];
    double s = 0.0;
    for (int i = blockDim.x * blockIdx.x + threadIdx.x; i < n; i += blockDim.x * gridDim.x) {
        x[i] += alpha * p[i];
        const double ri = r[i] - alpha * q[i];
        r[i] = ri;
        s = mode == 0 ? fmax(s, fabs(t[i] * ri)) : s + ri * ri;
    }
    s = mode == 0 ? block_max(s, shared) : block_sum(s, shared);
    if (threadIdx.x == 0) partial[blockIdx.x] = s;
}

// the stopping test: one more iteration counted; done once the measure is at most the limit
extern "C" __global__ void cg_check(const int blocks, const double* __restrict__ partial, const double limit,
                                    const int mode, int* done, int* iterations) {
    __shared__ double shared[THREADS];
    if (*done) return;
    double s = 0.0;
    for (int k = threadIdx.x; k < blocks; k += THREADS) s = mode == 0 ? fmax(s, partial[k]) : s + partial[k];
    s = mode == 0 ? block_max(s, shared) : block_sum(s, shared);
    __syncthreads();
    if (threadIdx.x == 0) {
        *iterations += 1;
        if (s <= limit) *done = 1;
    }
}

// beta = (r . z) / rz, rz = r . z, from the partial sums of r . z (one block)
extern "C" __global__ void cg_beta(const int blocks, const double* __restrict__ partial, double* scalars,
                                   const int* __restrict__ done) {
    __shared__ double shared[THREADS];
    if (*done) return;
    const double s = sum_of_partials(blocks, partial, shared);
    if (threadIdx.x == 0) {
        scalars[2] = s / scalars[0];
        scalars[0] = s;
    }
}

// rz = r . z from its partial sums, at the start (one block)
extern "C" __global__ void cg_first_rz(const int blocks, const double* __restrict__ partial, double* scalars) {
    __shared__ double shared[THREADS];
    const double s = sum_of_partials(blocks, partial, shared);
    if (threadIdx.x == 0) scalars[0] = s;
}

// p = z + beta p
extern "C" __global__ void cg_direction(const int n, const double* __restrict__ scalars, const double* __restrict__ z,
                                        double* __restrict__ p, const int* __restrict__ done) {
    if (*done) return;
    const int i = blockDim.x * blockIdx.x + threadIdx.x;
    if (i < n) p[i] = z[i] + scalars[2] * p[i];
}
"""
