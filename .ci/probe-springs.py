"""Where the time of a `mass_spring` Warp substep goes on a device: each kernel of a substep, a
substep without graphs and one inside the captured 256-substep graph, on the surface network of
the 1 k and 16 k phantoms.   python .ci/probe-springs.py [cuda:0|cpu]"""
import sys, time
import numpy as np
import warp as wp
from lungbench.contract import registry
from lungbench.core.errors import SkipRun, UserError
from lungbench.geometry.loading import load_mesh
from lungbench.physiology import scenarios
from lungbench.numerics.kernels import springs_warp as sw
from lungbench.numerics.kernels.warp_runtime import check_device

try:
    dev = check_device(sys.argv[1] if len(sys.argv) > 1 else "cuda:0")
except (UserError, SkipRun) as exc:
    print(f"probe-springs: {exc}", file=sys.stderr)
    sys.exit(2)
print("warp", wp.__version__, "mode", wp.config.mode, "verify_fp", wp.config.verify_fp, "verify_cuda", wp.config.verify_cuda)
for n in (1000, 16000):
    mesh = load_mesh(f"phantom:{n}")
    system = registry.create("mass_spring", structure="surface").network(mesh, scenarios.get("upright"))
    s = sw.DeviceSprings(system, dev)
    s.set_controller(mesh.volume, mesh.volume * 1.001, 256, 0.0, rest_volume=mesh.volume, compliance=1e9, dt=1e-7, tau_i=0.05, omega_b=1.0)
    print(f"n={s.n} springs={len(system.k)} faces={s._sizes[0]} levels={s._sizes} graphs={sorted(s._graphs)}")
    def timed(fn, reps=20):
        fn(); wp.synchronize_device(dev)
        t0 = time.perf_counter()
        for _ in range(reps): fn()
        wp.synchronize_device(dev)
        return (time.perf_counter() - t0) / reps
    print("  substep (no graph)  %.1f us" % (1e6 * timed(lambda: s._substep(0))))
    print("  face_volumes        %.1f us" % (1e6 * timed(lambda: wp.launch(sw.face_volumes, dim=s._sizes[0], inputs=[s.x[0], s.faces, s.levels[0]], device=dev))))
    for lv in range(1, len(s._sizes)):
        print(f"  chunk_sums[{lv}]       %.1f us" % (1e6 * timed(lambda: wp.launch(sw.chunk_sums, dim=s._sizes[lv], inputs=[s.levels[lv-1], s._sizes[lv-1], s.levels[lv]], device=dev))))
    print("  controller          %.1f us" % (1e6 * timed(lambda: wp.launch(sw.controller, dim=1, inputs=[s.levels[-1], s.state], device=dev))))
    args = s.vertex_step_inputs(0)
    print("  vertex_step         %.1f us" % (1e6 * timed(lambda: wp.launch(sw.vertex_step, dim=s.n, inputs=args, device=dev))))
    if s._graphs:
        print("  graph of 256 / 256  %.1f us" % (1e6 * timed(lambda: wp.capture_launch(s._graphs[256]), reps=3) / 256))
    print("  seconds_per_substep %.1f us" % (1e6 * s.seconds_per_substep(256, repeats=1)))
    x = s.x[0].numpy(); print("  finite", np.isfinite(x).all(), "max|x|", float(np.abs(x).max()))
    ss = np.diff(s.spring_start.numpy()); fs = np.diff(s.face_start.numpy())
    print("  springs/vertex max", ss.max(), "faces/vertex max", fs.max())
