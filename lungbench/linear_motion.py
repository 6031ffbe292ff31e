"""Motion linear in one scalar, ``x(s) = x0 + s·w``, with its volume control and a fast
NumPy per-frame update. Shared by every method whose breathing is one scalar times a field.
"""
from __future__ import annotations

import numpy as np

from .volume_control import CubicVolumeControl

#: vertices per block of the NumPy update: three float64 (n, 3) blocks stay in a 1 MiB L2
BLOCK = 8192


def precombined_update(rest: np.ndarray, velocity: np.ndarray, s: float) -> np.ndarray:
    """``rest + s·velocity``: the per-frame work once ``velocity = shot·direction`` is
    precombined (2 vector operations, 6 flops per vertex)."""
    return rest + s * velocity


def blocked_update(rest: np.ndarray, velocity: np.ndarray, s: float, out: np.ndarray, block: int = BLOCK) -> np.ndarray:
    """:func:`precombined_update` into ``out`` in cache-sized blocks: one pass over memory
    (read rest and velocity, write out) instead of a temporary per operation."""
    for start in range(0, len(rest), block):
        stop = start + block
        o = out[start:stop]
        np.multiply(velocity[start:stop], s, out=o)
        np.add(o, rest[start:stop], out=o)
    return out


class LinearMotion:
    """Rest positions, a velocity field and the cubic volume control that drives them."""

    def __init__(self, rest: np.ndarray, velocity: np.ndarray, faces: np.ndarray, volume_control: str = "exact"):
        self.rest = np.ascontiguousarray(rest, dtype=np.float64)
        self.velocity = np.ascontiguousarray(velocity, dtype=np.float64)
        self.control = CubicVolumeControl(self.rest, self.velocity, faces, volume_control)
        self._out = np.empty_like(self.rest)

    def frame(self, target_volume: float) -> np.ndarray:
        s = self.control.solve(target_volume)
        if s == 0.0:
            self._out[...] = self.rest  # the rest mesh, exactly
            return self._out
        return blocked_update(self.rest, self.velocity, s, self._out)
