"""A lung surface with fewer vertices, the same shape: quadric-error decimation
(fast-simplification), repaired into a closed manifold. The FEM reference meshes the interior of
such a copy when the surface is finer than its tet mesh needs, and interpolates back."""
from __future__ import annotations

import numpy as np

from lungbench.core.errors import MeshError


def coarser(mesh, n_vertices: int):
    """``mesh`` with about ``n_vertices`` vertices (its name says ``(coarse)``); a `MeshError`
    when the decimated surface cannot be repaired into a closed manifold."""
    import fast_simplification

    from lungbench.geometry.loading import repair

    V, F = fast_simplification.simplify(mesh.vertices.astype(np.float64), mesh.faces.astype(np.int32),
                                        target_reduction=1.0 - n_vertices / mesh.n_vertices)
    try:
        return repair(np.asarray(V, dtype=float), np.asarray(F), name=f"{mesh.name} (coarse)")
    except MeshError as exc:
        raise MeshError(f"the decimated surface is not usable ({exc})") from None
