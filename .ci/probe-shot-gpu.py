#!/usr/bin/env python3
"""The GPU part of the shot_solve study at chosen sizes only, into a folder (a probe on a GPU
machine before the whole `make bench-gpu`): ``python3 .ci/probe-shot-gpu.py OUT 4000 3000000``."""
import sys
from pathlib import Path

from lungbench.harness.run.studies import experiment, load_config

if __name__ == "__main__":
    out = Path(sys.argv[1])
    cfg = load_config("shot_solve", smoke=False)
    cfg["gpu_sizes"] = [int(n) for n in sys.argv[2:]] or cfg["gpu_sizes"]
    experiment("shot_solve").run(cfg, out, gpu=True)
    import pandas as pd

    df = pd.read_csv(out / "gpu.csv")
    cols = [c for c in ("n_vertices", "rho_mode", "solver", "cycle", "kernels", "per_graph", "status", "iterations",
                        "seconds", "residual", "bytes_per_iteration", "bandwidth_fraction", "reason") if c in df]
    print(df[cols].to_string())
