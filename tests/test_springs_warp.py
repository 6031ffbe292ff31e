"""The Warp path of ``mass_spring`` (fused substep kernels, a CUDA graph a frame) against the
NumPy step, on every available device (``cpu`` always)."""
import numpy as np
import pytest

from lungbench.contract import registry
from lungbench.core.errors import UserError
from lungbench.physiology import scenarios
from lungbench.numerics.kernels.springs_warp import DeviceSprings
from lungbench.numerics.kernels.warp_runtime import warp

wp = warp()
DEVICES = (["cpu"] if wp.is_cpu_available() else []) + (["cuda:0"] if wp.is_cuda_available() else [])


def _pair(phantom, **params):
    mesh = phantom("phantom:255")
    runs = []
    for backend, device in (("numpy", "cpu"), ("warp", params.pop("device", "cpu"))):
        m = registry.create("mass_spring", backend=backend, device=device, **params)
        m.prepare(mesh, scenarios.get("upright"))
        runs.append(m)
    return mesh, runs


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("params", [{"structure": "tets"},
                                    {"structure": "surface", "spring_damping": 0.5, "anchor": "tethers"}])
def test_frames_match_the_numpy_step(phantom, device, params):
    """Several frames of a breath (the controller on the device included) agree with NumPy to
    rounding: the two sum the volume and the forces in different orders."""
    mesh, (host, dev) = _pair(phantom, device=device, **params)
    targets = mesh.volume + np.array([20.0, 60.0, 90.0, 60.0]) * 1000.0
    for target in targets:
        a, b = host.frame(target).copy(), dev.frame(target).copy()
        assert np.all(np.isfinite(b))
        scale = np.abs(a - mesh.vertices).max()
        assert scale > 0.1  # it moved
        assert np.abs(a - b).max() <= 1e-9 * scale + 1e-12
    assert dev._p_integral == pytest.approx(host._p_integral, rel=1e-8, abs=1e-15)
    assert dev.substeps_done == host.substeps_done


@pytest.mark.parametrize("device", DEVICES)
def test_odd_substep_counts_end_in_the_first_buffer(phantom, device):
    """3 substeps a frame: the state comes back from the second buffer (one copy) and agrees."""
    mesh, (host, dev) = _pair(phantom, device=device, structure="surface", substeps=3, frame_s=1e-4)
    for target in mesh.volume + np.array([1.0, 2.0, 3.0]):
        a, b = host.frame(target).copy(), dev.frame(target).copy()
        scale = np.abs(a - mesh.vertices).max()
        assert scale > 0
        assert np.abs(a - b).max() <= 1e-9 * scale + 1e-13
    assert dev.substeps_done == 9


def test_warp_runs_only_the_explicit_integrator():
    with pytest.raises(UserError, match="explicit"):
        registry.create("mass_spring", backend="warp", integrator="implicit")
    with pytest.raises(UserError, match="needs backend=warp"):
        registry.create("mass_spring", device="cuda:0")


@pytest.mark.parametrize("device", DEVICES)
def test_substep_timing_restores_the_state(phantom, device):
    mesh = phantom("phantom:255")
    system = registry.create("mass_spring", structure="surface").build(mesh, scenarios.get("upright"))
    dev = DeviceSprings(system, device)
    before = dev.x[0].numpy().copy()
    assert dev.seconds_per_substep(substeps=4, repeats=2) > 0
    assert np.array_equal(dev.x[0].numpy(), before)
