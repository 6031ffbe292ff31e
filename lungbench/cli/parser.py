"""The ``lungbench`` command line's parser: one function a group of subcommands, each bound to its
command in `lungbench.cli.commands`."""
from __future__ import annotations

import argparse

from lungbench.cli import commands as c
from lungbench.cli.landmarks import add_deform_options, add_landmarks_command
from lungbench.harness import compare_rules
from lungbench.harness.compare_rules import MIN_SECONDS

BUILT_IN_MESHES = ("phantom:N, anatomical:N (each also -left:N and -pair:N) or irregular:<mesh>:<N>[:<seed>], "
                   "e.g. irregular:anatomical:4000:1")

#: exit codes of `deform` (README "Command line"): 0 ok, or degraded (every frame computed, but the
#: surface is damaged: said on stderr and in run.json), 1 the run failed (unstable, failed, error,
#: skipped), 2 a user error (nothing run), 130 interrupted


def _anatomy_flags(s) -> None:
    """``--orientation``, ``--side`` and ``--hilum`` (lungbench.geometry.anatomy) on a subcommand."""
    s.add_argument("--orientation", default="RAS", metavar="CODE",
                   help="the file's patient frame: where its x, y, z grow towards (RAS, the default; LPS for "
                        "DICOM/ITK; LAS, ...); converted to RAS on load, exports written back in it")
    s.add_argument("--side", default=None, metavar="SIDE[,SIDE]",
                   help="each lung's side, right or left, in component order (default: from the mesh)")
    s.add_argument("--hilum", default=None, metavar="X,Y,Z[;X,Y,Z]",
                   help="hilum point(s) in the file's frame and units; each goes to the nearest lung "
                        "(default: the medial surface at mid-height)")


def _mask_flags(s) -> None:
    """``--labels`` and ``--target-vertices`` for a label image (lungbench.geometry.masks)."""
    s.add_argument("--labels", default=None, metavar="SIDE=VALUE[,SIDE=VALUE]",
                   help="a label image's lungs, e.g. right=1,left=2 (right=13+14+15 joins labels; default: the "
                        "two largest components of the nonzero voxels, sides from their position)")
    s.add_argument("--target-vertices", default=None, metavar="N",
                   help="a label image's lung surfaces are decimated to about N vertices each (default 6000)")


def _dvf_flags(s) -> None:
    """``--dvf-*``: the displacement fields of ``--export dvf`` (lungbench.harness.report.dvf)."""
    s.add_argument("--dvf-reference", default=None, metavar="IMAGE",
                   help="--export dvf: the grid to write the fields on (default: the label image's)")
    s.add_argument("--dvf-direction", default="inverse", choices=["inverse", "forward"],
                   help="--export dvf: inverse (default; EI points -> EE points, what sitk.Resample needs to warp EE "
                        "images into the EI shape) or forward (EE points -> EI points)")
    s.add_argument("--dvf-every", default=None, metavar="N", help="--export dvf: every N-th frame (default: the peak only)")
    s.add_argument("--dvf-format", default="nii.gz", choices=["nii.gz", "mha"], help="--export dvf: file format")
    s.add_argument("--dvf-outside", default="extend", choices=["extend", "zero"],
                   help="--export dvf: outside the lungs, the nearest surface point's displacement tapered to zero "
                        "over 20 mm or pi x the largest displacement, if longer (extend, the default), or zero")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lungbench", description="Benchmark harness for breathing-lung deformation.")
    p.add_argument("--verbose", action="store_true", help="show tracebacks and debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_mesh_commands(sub)
    _add_deform(sub)
    add_landmarks_command(sub)
    _add_run_commands(sub)
    _add_folder_commands(sub)
    return p


def _add_mesh_commands(sub) -> None:
    """``methods`` and ``mesh-info``."""
    s = sub.add_parser("methods", help="list the registered methods")
    s.add_argument("--params", dest="verbose_params", action="store_true",
                   help="also list each method's parameters, default first")
    s.set_defaults(func=c.cmd_methods)

    s = sub.add_parser("mesh-info", help="check a mesh and print its counts, volume and bounding box")
    s.add_argument("path", help=f"a mesh file meshio reads, a label image, or a built-in mesh: {BUILT_IN_MESHES}")
    s.add_argument("--units", default=None, choices=["mm", "cm", "m"],
                   help="units of the file's coordinates (default mm; an implausible lung volume is flagged)")
    _anatomy_flags(s)
    _mask_flags(s)
    s.set_defaults(func=c.cmd_mesh_info)


def _add_deform(sub) -> None:
    """``deform``: one run into a folder."""
    s = sub.add_parser("deform", help="deform a mesh over a schedule; write metrics.csv and frames.pvd",
                       epilog="--out gets one whole run (written beside it, then swapped in) with run.json; a run "
                              "that fails or is interrupted leaves an earlier output untouched and goes to OUT.failed/. "
                              "Exit codes: 0 ok, or degraded (every frame computed, the surface damaged: a warning "
                              "line says how), 1 the run failed (see run.json), 2 a user error (nothing run), "
                              "130 interrupted.")
    s.add_argument("--mesh", required=True, help=f"a mesh file meshio reads, or a built-in mesh: {BUILT_IN_MESHES}")
    s.add_argument("--method", required=True, help="a method name (see `lungbench methods`)")
    s.add_argument("--param", action="append", metavar="KEY=VALUE", help="a method parameter (repeatable)")
    s.add_argument("--scenario", default="upright", help="a scenario of configs/scenarios.toml")
    s.add_argument("--schedule", default=None, help="ramp, sine, lujan, xcat, deep, breath-hold, copd")
    s.add_argument("--schedule-param", action="append", metavar="KEY=VALUE",
                   help="a schedule parameter: tidal_ml, period_s, fps, cycles, steps, ...")
    s.add_argument("--units", default=None, choices=["mm", "cm", "m"],
                   help="units of the mesh file's coordinates (default mm; a lung volume implausible in mm is "
                        "refused unless --units is given)")
    s.add_argument("--force", action="store_true",
                   help="write even when the estimated output is above the budget (2 GiB) or the free disk space")
    s.add_argument("--lung-shares", default=None, metavar="A,B",
                   help="how the volume change splits between the lungs (default: by rest volume)")
    s.add_argument("--export", default="pvd", metavar="LIST", help="comma-separated: pvd, xdmf, obj, ply, stl, gif, "
                   "dvf (displacement fields on an image grid)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--target-surface", default=None, metavar="FILE",
                   help="a closed surface (e.g. the lung's end-inhale one, same frame and units) that fem's sliding "
                        "cavity drives the lung onto, frictionless, hilum held; the schedule's volume change "
                        "becomes the target's unless --schedule-param tidal_ml is given")
    _anatomy_flags(s)
    add_deform_options(s)
    _mask_flags(s)
    _dvf_flags(s)
    s.set_defaults(func=c.cmd_deform)


def _add_run_commands(sub) -> None:
    """``bench``, ``sweep`` and ``compare``."""
    s = sub.add_parser("bench", help="run the experiments and write the report")
    s.add_argument("--smoke", action="store_true", help="the small version (under 2 minutes)")
    s.add_argument("--out", default="out/bench", help="results folder (default: out/bench; `make reference` writes results)")
    s.add_argument("--only", default=None, help="comma-separated experiment names")
    s.add_argument("--gpu", action="store_true", help="add the CUDA runs (results into OUT/gpu)")
    s.add_argument("--config", default=None, metavar="TOML", help="your config: [experiment] tables of any experiment's keys")
    s.add_argument("--set", action="append", default=[], metavar="EXPERIMENT.KEY=VALUE",
                   help="one config value (TOML syntax; repeatable), e.g. stiffness.mesh=phantom:255")
    s.add_argument("--reuse-failed", action="store_true", help="reuse cached runs that failed or crashed")
    s.add_argument("--dask", default=None, metavar="ADDRESS", help="runs as Dask tasks: local:N, local-cuda:N or tcp://HOST:8786")
    s.add_argument("--parallel-timing", action="store_true",
                   help="with --dask, let the timing-sensitive runs (scaling, paper_claims, convergence) go to the "
                        "workers too")
    s.set_defaults(func=c.cmd_bench)

    s = sub.add_parser("sweep", help="a grid of meshes x methods x scenarios x schedules into tidy tables")
    s.add_argument("--mesh", action="append", required=True, help=f"a mesh file, a glob or a built-in mesh ({BUILT_IN_MESHES}); repeatable")
    s.add_argument("--method", action="append", required=True, metavar="GRID",
                   help="a method with a parameter grid, e.g. 'southwell[solver=cg,jacobi;rho=0.9,0.99]' (repeatable)")
    s.add_argument("--scenario", action="append", default=None, help="a scenario (repeatable; default upright)")
    s.add_argument("--schedule", action="append", default=None, metavar="GRID",
                   help="a schedule with a parameter grid, e.g. 'sine[cycles=1]' (repeatable; default ramp)")
    s.add_argument("--units", default=None, choices=["mm", "cm", "m"],
                   help="units of the mesh files' coordinates (default mm; a lung volume implausible in mm is "
                        "refused unless --units is given)")
    s.add_argument("--prepare-repeats", type=int, default=3, help="time prepare this many times, keep the median (default 3)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--reuse-failed", action="store_true", help="reuse cached runs that failed or crashed")
    s.add_argument("--dask", default=None, metavar="ADDRESS", help="runs as Dask tasks: local:N, local-cuda:N or tcp://HOST:8786")
    s.set_defaults(func=c.cmd_sweep)

    s = sub.add_parser("compare", help="compare two results folders; exit 1 on a regression")
    s.add_argument("old", help="the reference results folder")
    s.add_argument("new", help="the results folder to check")
    s.add_argument("--factor", type=float, default=compare_rules.FACTOR,
                   help=f"timing ratio listed beyond this (default {compare_rules.FACTOR:g}: the noise of two idle runs)")
    s.add_argument("--tolerance", type=float, default=1e-6,
                   help="relative tolerance of non-timing numbers (default 1e-6)")
    s.add_argument("--min-seconds", type=float, default=MIN_SECONDS,
                   help=f"timings below this in both are not judged (default {MIN_SECONDS:g} s: shorter ones are noise)")
    s.add_argument("--ignore-timings", action="store_true", help="list timing ratios but never count them as regressions")
    s.set_defaults(func=c.cmd_compare)


def _add_folder_commands(sub) -> None:
    """``cache``, ``report`` and ``view``: folders lungbench wrote."""
    s = sub.add_parser("cache", help="the cache of tet meshes and large phantoms ($LUNGBENCH_CACHE, "
                                     "default ~/.cache/lungbench)")
    s.add_argument("action", choices=["path", "clear"], help="path: print the folder; clear: remove lungbench's entries from it")
    s.set_defaults(func=c.cmd_cache)

    s = sub.add_parser("report", help="rebuild REPORT.md (a sweep's: SUMMARY.md) and its figures from saved results")
    s.add_argument("dir", help="the --out folder of `bench` (every study or some) or of `sweep`")
    s.add_argument("--html", action="store_true",
                   help="also write DIR/report.html: every table and figure, interactive plots, the WebGL viewer "
                        "(a bench's); every string of the folder shown as text")
    s.set_defaults(func=c.cmd_report)

    s = sub.add_parser("view", help="the WebGL breathing viewer for `deform` output folders (side by side)")
    s.add_argument("out_dirs", nargs="+", metavar="OUT_DIR", help="a `deform --export pvd` output folder (one or more, same mesh)")
    s.add_argument("--reference", default=None, metavar="OUT_DIR", help="one of the folders: colour by the difference to it")
    s.add_argument("--page", default=None, help="where to write the page (default: OUT_DIR/viewer.html of the first)")
    s.add_argument("--no-open", action="store_true", help="print the page's path instead of opening a browser")
    s.set_defaults(func=c.cmd_view)
