"""Where a method's `prepare` spends its time: the prepare the harness times (the mesh loaded and its
topology made first, as the runner does), repeated, and cProfile's top functions of the last one.
    python .ci/profile-prepare.py [n_vertices] [method] [key=value ...]
e.g. python .ci/profile-prepare.py 3000000 southwell backend=warp device=cuda:0 solver=jacobi"""
import cProfile
import io
import pstats
import sys
import time

from lungbench.contract import registry
from lungbench.core.config import parse_value
from lungbench.core.errors import NumericalFailure, SkipRun, UserError
from lungbench.geometry.loading import load_mesh
from lungbench.physiology import scenarios

USAGE = "usage: python .ci/profile-prepare.py [n_vertices] [method] [key=value ...]"


def main(argv) -> pstats.Stats:
    n = int(argv[0]) if argv else 3000000
    name = argv[1] if len(argv) > 1 else "southwell"
    params = {}
    for arg in argv[2:]:
        key, sep, value = arg.partition("=")
        if not sep:
            raise UserError(f"{arg!r} is not key=value")
        params[key] = parse_value(value)
    t0 = time.perf_counter()
    mesh = load_mesh(f"phantom:{n}")
    _ = mesh.n_components, mesh.volume  # the runner reads these before it times prepare
    print(f"mesh {n}: {time.perf_counter() - t0:.2f} s (not timed below)")
    scenario = scenarios.get("upright")
    method = registry.create(name, **params)
    skip, reason = method.skip(mesh, scenario)
    if skip:
        raise SkipRun(reason)
    method.compile()
    for k in range(3):
        profile = cProfile.Profile()
        t0 = time.perf_counter()
        profile.enable()
        method.prepare(mesh, scenario)
        profile.disable()
        print(f"{method.short_label} prepare {k + 1}: {time.perf_counter() - t0:.3f} s")
    return pstats.Stats(profile, stream=io.StringIO())


try:
    stats = main(sys.argv[1:])
except (UserError, SkipRun, NumericalFailure, ValueError) as exc:
    print(f"profile-prepare: {exc} ({USAGE})", file=sys.stderr)
    sys.exit(2)
stats.sort_stats("tottime").print_stats(25)
print(stats.stream.getvalue())
