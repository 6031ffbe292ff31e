"""Writing a breathing sequence: a ParaView time series (``frames.pvd`` + one VTU per frame)."""
from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import meshio
import numpy as np

from .mesh import Mesh
from .results import atomic_write_text


def write_vtu(path, mesh: Mesh, positions: np.ndarray, point_data: dict) -> None:
    """One frame as VTU, written to a temporary file and renamed (atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.vtu")
    m = meshio.Mesh(positions, [("triangle", mesh.faces)], point_data=point_data)
    try:
        meshio.write(tmp, m, file_format="vtu")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class PvdSeries:
    """Frames as ``<out>/frames/frame_0000.vtu``…, indexed by ``<out>/frames.pvd``."""

    def __init__(self, out_dir, mesh: Mesh, static_fields: dict | None = None):
        self.out = Path(out_dir)
        self.mesh = mesh
        self.static = {k: np.asarray(v, dtype=float) for k, v in (static_fields or {}).items()}
        self.entries: list[tuple[float, str]] = []

    def add(self, time_s: float, positions: np.ndarray) -> None:
        name = f"frames/frame_{len(self.entries):04d}.vtu"
        data = {"displacement": positions - self.mesh.vertices, **self.static}
        write_vtu(self.out / name, self.mesh, positions, data)
        self.entries.append((float(time_s), name))

    def close(self) -> None:
        lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "  <Collection>"]
        for t, name in self.entries:
            lines.append(f'    <DataSet timestep="{t:.6g}" part="0" file={quoteattr(name)}/>')
        lines += ["  </Collection>", "</VTKFile>", ""]
        atomic_write_text(self.out / "frames.pvd", "\n".join(lines))
