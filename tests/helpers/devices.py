"""The Warp devices a kernel test runs on: ``cpu`` where Warp has its CPU compiler (CI), and the
CUDA device where there is one, marked ``gpu`` so that ``-m "not gpu"`` leaves it out."""
import pytest


def warp_devices(cuda: str = "cuda:0") -> list:
    """``["cpu", pytest.param(cuda, marks=gpu)]``, each only where present; a list for parametrize."""
    import warp as wp

    devices = ["cpu"] if wp.is_cpu_available() else []
    if wp.is_cuda_available():
        devices.append(pytest.param(cuda, marks=pytest.mark.gpu, id=cuda))
    return devices


def cupy_module():
    """``(cupy, marks)`` for a test module of CuPy kernels: the module is skipped without CuPy, and
    ``marks`` (its ``pytestmark``) mark it ``gpu`` and skip it without a CUDA device."""
    cp = pytest.importorskip("cupy")
    try:
        has_device = cp.cuda.runtime.getDeviceCount() > 0
    except Exception:  # noqa: BLE001 - no driver: no device
        has_device = False
    return cp, [pytest.mark.gpu, pytest.mark.skipif(not has_device, reason="needs a CUDA device")]
