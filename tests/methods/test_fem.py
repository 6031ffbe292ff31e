"""The FEM reference against known answers: the patch test, Lamé's thick sphere with its
convergence rate, a stiff inclusion, and mirror symmetry."""
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from lungbench.contract import registry
from lungbench.physiology import scenarios
from lungbench.numerics.elasticity import solve_traction, tet_mesh
from lungbench.geometry.mesh import Mesh


def sphere_surface(n, radius, inward=False):
    k = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * k / n)
    azimuth = np.pi * (1 + 5**0.5) * k
    V = radius * np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])
    F = ConvexHull(V).simplices
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a) > 0
    F[~outward] = F[~outward][:, ::-1]
    return V, (F[:, ::-1] if inward else F)


def test_patch_test_uniform_traction_gives_uniform_strain(phantom):
    mesh = phantom("phantom:1000")
    tet = tet_mesh(mesh.vertices, mesh.faces)
    E, nu, p = 3e-3, 0.4, 1e-4
    u = solve_traction(tet, np.full(len(tet.tets), E), nu, p, fixed_nodes=None).displacement
    strain = p * (1 - 2 * nu) / E
    exact = strain * (tet.nodes - tet.nodes.mean(axis=0))
    assert np.abs(u - exact).max() <= 1e-9 * np.abs(exact).max()


def lame_error(n_outer, a=1.0, b=2.0, E=1.0, nu=0.3, p=1.0):
    Vo, Fo = sphere_surface(n_outer, b)
    Vi, Fi = sphere_surface(max(n_outer // 4, 20), a, inward=True)
    V = np.vstack([Vo, Vi])
    F = np.vstack([Fo, Fi + len(Vo)])
    h = b * np.sqrt(4 * np.pi / n_outer)
    tet = tet_mesh(V, F, max_volume=h**3 / 6, cache=False)
    centre = tet.nodes[tet.tets].mean(axis=1)
    tets = tet.tets[np.linalg.norm(centre, axis=1) > a]  # drop the cavity TetGen filled too
    used = np.unique(tets)
    remap = -np.ones(len(tet.nodes), dtype=np.int64)
    remap[used] = np.arange(len(used))
    from lungbench.numerics.elasticity import TetMesh

    shell = TetMesh(tet.nodes[used], remap[tets], 0)
    inner = lambda mid: np.linalg.norm(mid, axis=0) < 0.5 * (a + b)  # noqa: E731 - the loaded facets
    u = solve_traction(shell, np.full(len(shell.tets), E), nu, -p, fixed_nodes=None, loaded=inner).displacement
    r = np.linalg.norm(shell.nodes, axis=1)
    exact_r = p * a**3 / (E * (b**3 - a**3)) * ((1 - 2 * nu) * r + (1 + nu) * b**3 / (2 * r**2))
    exact = exact_r[:, None] * shell.nodes / r[:, None]
    return h, float(np.sqrt(((u - exact) ** 2).sum(axis=1).mean()) / np.sqrt((exact**2).sum(axis=1).mean()))


def test_thick_walled_sphere_converges_at_the_expected_rate():
    hs, errors = zip(*[lame_error(n) for n in (150, 400, 1100)])
    rate = np.polyfit(np.log(hs), np.log(errors), 1)[0]
    assert errors[-1] < errors[0]
    assert 1.5 <= rate <= 3.0, (hs, errors, rate)  # P1 with a faceted boundary: O(h²)


def test_a_stiff_inclusion_displaces_less(phantom):
    mesh = phantom("phantom:1000")
    fields = scenarios.get("tumour").fields(mesh)
    inside = fields.pathology_factor < 0.5
    healthy, stiff = registry.create("fem"), registry.create("fem")
    healthy.prepare(mesh, scenarios.get("upright"))
    stiff.prepare(mesh, scenarios.get("tumour").replace(modifier_factor=0.01))
    target = mesh.volume * 1.1
    u_h = np.linalg.norm(healthy.frame(target).copy() - mesh.vertices, axis=1)
    u_s = np.linalg.norm(stiff.frame(target).copy() - mesh.vertices, axis=1)
    assert u_s[inside].mean() < 0.8 * u_h[inside].mean()


def test_a_mirrored_mesh_gives_the_mirrored_field(phantom):
    from lungbench.geometry.anatomy import hilum_vertices
    from lungbench.numerics.elasticity import TetMesh

    mesh = phantom("phantom:1000")
    tet = tet_mesh(mesh.vertices, mesh.faces)
    centre = tet.nodes[tet.tets].mean(axis=1)
    young = 3e-3 * (1.0 + 0.5 * np.tanh(centre[:, 0] / 20.0) + 0.3 * np.cos(centre[:, 2] / 30.0))  # not symmetric
    fixed = np.flatnonzero(hilum_vertices(mesh))
    flip = np.array([-1.0, 1.0, 1.0])
    mirrored = TetMesh(tet.nodes * flip, tet.tets[:, [1, 0, 2, 3]], tet.n_surface)
    u = solve_traction(tet, young, 0.4, 1e-4, fixed).displacement
    v = solve_traction(mirrored, young, 0.4, 1e-4, fixed).displacement
    np.testing.assert_allclose(v * flip, u, atol=1e-8 * np.abs(u).max())


@pytest.mark.parametrize("bad", [{"poisson": 0.5}, {"young_kpa": -1.0}, {"order": 3}, {"loading": "vacuum"},
                                 {"loading": "cavity", "constraint": "minimal"}, {"device": "gpu"},
                                 {"device": "cuda:0", "linear_solver": "direct"}, {"linear_solver": "lu"}])
def test_out_of_range_parameters_are_refused(bad):
    from lungbench.core.errors import UserError

    with pytest.raises(UserError, match="fem"):
        registry.create("fem", **bad)


def test_a_coarser_tet_mesh_interpolated_onto_the_surface_agrees(phantom):
    mesh = phantom("phantom:4000")
    scenario = scenarios.get("upright")
    full, coarse = registry.create("fem"), registry.create("fem", max_tet_vertices=1000)
    full.prepare(mesh, scenario)
    coarse.prepare(mesh, scenario)
    assert coarse.stats()["coarse_tet_mesh"] and not full.stats()["coarse_tet_mesh"]
    target = mesh.volume * 1.1
    u_full = full.frame(target).copy() - mesh.vertices
    u_coarse = coarse.frame(target).copy() - mesh.vertices
    assert np.linalg.norm(u_coarse - u_full) / np.linalg.norm(u_full) < 0.08


def test_surface_interpolation_reproduces_linear_fields():
    from lungbench.geometry.surface import surface_interpolation
    from lungbench.geometry.loading import load_mesh

    coarse, fine = load_mesh("phantom:500"), load_mesh("phantom:3000")
    face, bary = surface_interpolation(coarse.vertices, coarse.faces, coarse.vertices[:50] * 0.999 + 0.001 * coarse.centroid)
    field = coarse.vertices @ np.array([[1.0, 0.5, -2.0]]).T  # linear: interpolated exactly on each triangle
    got = np.einsum("ik,ik->i", bary, field[coarse.faces[face], 0])
    np.testing.assert_allclose(got, field[:50, 0], atol=0.05 * np.abs(field).max())
    face, bary = surface_interpolation(coarse.vertices, coarse.faces, fine.vertices)
    assert np.allclose(bary.sum(axis=1), 1.0) and (bary >= 0).all()


def test_surface_interpolation_finds_points_on_the_surface_exactly():
    """A point on a triangle (a random convex combination of its corners) is its own projection:
    the chosen face and barycentric coordinates give the point back, whichever face holds it."""
    from lungbench.geometry.loading import load_mesh
    from lungbench.geometry.surface import surface_interpolation

    mesh = load_mesh("phantom:4000")
    rng = np.random.default_rng(7)
    faces = rng.integers(0, len(mesh.faces), size=3000)
    weights = rng.dirichlet(np.ones(3), size=len(faces))
    points = np.einsum("ik,ikj->ij", weights, mesh.vertices[mesh.faces[faces]])
    face, bary = surface_interpolation(mesh.vertices, mesh.faces, points)
    back = np.einsum("ik,ikj->ij", bary, mesh.vertices[mesh.faces[face]])
    assert np.abs(back - points).max() < 1e-9 * np.abs(mesh.vertices).max()
    assert (face == faces).mean() > 0.99  # the same face, but for points on a shared edge or corner


def test_the_sliding_solve_agrees_between_amg_cg_and_the_direct_solver(phantom, monkeypatch):
    """The pyamg path works in the rotated (normal, tangent, tangent) dofs as well."""
    import lungbench.numerics.elasticity as elasticity
    from lungbench.geometry.anatomy import hilum_vertices, lung_anatomy
    from lungbench.numerics.cavity import thoracic_cavity
    from lungbench.physiology.breathing_mechanics import cavity_shares

    mesh = phantom("anatomical:400")
    tet = tet_mesh(mesh.vertices, mesh.faces)
    cavity = thoracic_cavity(mesh, lung_anatomy(mesh), cavity_shares("upright"))
    held = np.flatnonzero(hilum_vertices(mesh))
    young = np.full(len(tet.tets), 3e-3)
    direct = elasticity.solve_sliding(tet, young, 0.4, cavity, held)
    monkeypatch.setattr(elasticity, "DIRECT_MAX_DOFS", 10)
    amg = elasticity.solve_sliding(tet, young, 0.4, cavity, held, tol=1e-12)
    assert direct.solver == "direct" and amg.solver == "pyamg-cg" and amg.iterations < 100
    np.testing.assert_allclose(amg.displacement, direct.displacement, atol=1e-8 * np.abs(direct.displacement).max())


@pytest.mark.parametrize("loading", ["cavity", "traction"])
def test_the_portable_amg_cg_agrees_with_the_direct_solve(phantom, loading):
    """linear_solver=amg is the V-cycle that runs on a GPU through CuPy; here on the host
    (NumPy/SciPy), against SuperLU, in the sliding (rotated dofs) and traction solves."""
    mesh = phantom("anatomical:400")
    runs = {}
    for solver in ("direct", "amg"):
        m = registry.create("fem", loading=loading, linear_solver=solver)
        m.prepare(mesh, scenarios.get("upright"))
        runs[solver] = m
    direct, amg = runs["direct"].solution, runs["amg"].solution
    assert direct.solver == "direct" and amg.solver == "amg-cg@cpu"
    assert 1 < amg.iterations < 100, amg.iterations  # the rigid modes as near-null space keep it short
    scale = np.abs(direct.displacement).max()
    np.testing.assert_allclose(amg.displacement, direct.displacement, atol=1e-8 * scale)


def test_amg_cg_on_a_p2_traction_solve_agrees_with_the_direct_solve():
    V, F = sphere_surface(120, 10.0)
    tet = tet_mesh(V, F)
    young = np.full(len(tet.tets), 3e-3)
    direct = solve_traction(tet, young, 0.4, 1e-4, order=2, linear_solver="direct")
    amg = solve_traction(tet, young, 0.4, 1e-4, order=2, linear_solver="amg")
    np.testing.assert_allclose(amg.displacement, direct.displacement, atol=1e-8 * np.abs(direct.displacement).max())


def test_fem_on_a_missing_gpu_is_skipped_with_a_reason(phantom):
    try:
        import cupy

        has_gpu = cupy.cuda.runtime.getDeviceCount() > 0
    except (ImportError, RuntimeError):
        has_gpu = False
    m = registry.create("fem", device="cuda:0")
    skip, reason = m.skip(phantom("phantom:255"), scenarios.get("upright"))
    assert skip is (not has_gpu)
    if not has_gpu:
        assert "device=cpu" in reason
