"""`lungbench.numerics.tet_mesh.node_lungs`: every tet node's lung, by the solid's connected regions,
against the nearest-surface-vertex rule it replaces, on one lung, the anatomical pair and a
decimated solid of a finer pair; and its fallback where the regions do not match the lungs."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from lungbench.geometry.loading import load_mesh
from lungbench.geometry.mesh import Mesh
from lungbench.numerics.tet_mesh import node_lungs, tet_mesh


def _nearest_rule(tet, mesh):
    return mesh.components[cKDTree(mesh.vertices).query(tet.nodes)[1]]


@pytest.mark.parametrize("name", ["phantom:1000", "anatomical:1000"])
def test_node_lungs_match_the_nearest_vertex_rule(name):
    mesh = load_mesh(name)
    tet = tet_mesh(mesh.vertices, mesh.faces)
    got = node_lungs(tet, mesh)
    assert np.array_equal(got, _nearest_rule(tet, mesh))
    assert set(got.tolist()) == set(range(mesh.n_components))


def test_a_coarser_solid_s_nodes_get_the_fine_mesh_s_lungs():
    from lungbench.methods.fem import coarser

    fine = load_mesh("anatomical:16000")
    solid = coarser(fine, 2000)
    tet = tet_mesh(solid.vertices, solid.faces)
    assert np.array_equal(node_lungs(tet, fine), _nearest_rule(tet, fine))


def test_regions_that_do_not_match_the_lungs_fall_back_to_the_nearest_vertex():
    pair = load_mesh("anatomical:1000")
    right = pair.components == 0
    keep = np.flatnonzero(right)
    index = -np.ones(pair.n_vertices, dtype=np.int64)
    index[keep] = np.arange(len(keep))
    faces = index[pair.faces[right[pair.faces].all(axis=1)]]
    one = Mesh(pair.vertices[keep], faces, name="right lung")
    tet = tet_mesh(one.vertices, one.faces)  # one region, against a mesh of two lungs
    got = node_lungs(tet, pair)
    assert np.array_equal(got, _nearest_rule(tet, pair)) and set(got.tolist()) == {0}
