"""``lungbench bench``: run every experiment from its config, then rebuild the report.

Experiments are the modules of ``lungbench.experiments`` listed in :data:`EXPERIMENTS`; each
has ``NAME``, ``TITLE``, ``DEFAULTS`` (the valid config keys), ``steps(cfg)`` (for the
progress bar), ``run(cfg, out, progress[, cache_dir])`` writing its rows under
``<results>/<NAME>/``, and ``report(folder, figures) -> markdown`` that reads only those rows.
"""
from __future__ import annotations

import importlib
import inspect
import time
from pathlib import Path

from tqdm import tqdm

from .config import builtin_config, validated
from .errors import unknown_name
from .results import write_json
from .sysinfo import metadata

EXPERIMENTS = ("paper_claims", "convergence", "stiffness")


def experiment(name: str):
    if name not in EXPERIMENTS:
        raise unknown_name("experiment", name, EXPERIMENTS)
    return importlib.import_module(f"lungbench.experiments.{name}")


def load_config(name: str, smoke: bool) -> dict:
    module = experiment(name)
    return validated(builtin_config(name), module.DEFAULTS, f"configs/{name}.toml", smoke=smoke)


def run_bench(out: Path, smoke: bool = False, only: str | None = None, gpu: bool = False) -> Path:
    from .report import write_report

    names = EXPERIMENTS if not only else tuple(n.strip() for n in only.split(",") if n.strip())
    modules = {n: experiment(n) for n in names}  # unknown names fail before any work
    configs = {n: load_config(n, smoke) for n in names}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "metadata.json", {**metadata(), "smoke": smoke, "started": time.strftime("%Y-%m-%d %H:%M:%S %Z")})
    total = sum(m.steps(configs[n]) for n, m in modules.items())
    timings = {}
    with tqdm(total=total, desc="bench", unit="step", dynamic_ncols=True) as bar:
        for name, module in modules.items():
            bar.set_postfix_str(name)
            t0 = time.perf_counter()
            folder = out / name
            folder.mkdir(parents=True, exist_ok=True)
            kwargs = {}
            if "cache_dir" in inspect.signature(module.run).parameters:
                kwargs["cache_dir"] = out / "runs"
            module.run(configs[name], folder, bar, **kwargs)
            timings[name] = time.perf_counter() - t0
    write_json(out / "timings.json", timings)
    return write_report(out)
