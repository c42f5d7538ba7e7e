"""make_coverage picks the backend in the open, every backend offers the Coverage interface with the
same signatures, and the old name BatchedCoverage still works (with a DeprecationWarning)."""

import inspect
import math

import numpy as np
import pytest
import torch

from cvm_bench.coverage import (
    Coverage,
    FloorPlan,
    NativeCoverage,
    ReferenceCoverage,
    make_coverage,
    native,
)
from cvm_bench.coverage.fog_torch import TorchCoverage


@pytest.fixture(scope="module")
def plans():
    return [FloorPlan.single_room(4.0, 4.0), FloorPlan.generate("2F18R-hard", 0)]


@pytest.fixture(scope="module")
def backends(plans):
    return {"reference": make_coverage(plans, native=False), "native": make_coverage(plans),
            "torch": make_coverage(plans, device="cpu"), "torch-torch": make_coverage(plans, device="cpu", native=False)}


def test_make_coverage_picks_by_device_and_native(backends):
    assert native.load() is not None  # test_native checks the build; here it is a precondition
    assert type(backends["reference"]) is ReferenceCoverage and type(backends["native"]) is NativeCoverage
    assert isinstance(backends["native"], ReferenceCoverage)  # the C form of the reference
    assert backends["reference"].device is None and backends["native"].device is None
    for key in ("torch", "torch-torch"):
        assert type(backends[key]) is TorchCoverage and backends[key].device == torch.device("cpu")


def test_every_backend_is_a_coverage_with_the_same_signatures(backends):
    members = [n for n in vars(Coverage) if not n.startswith("_")]
    assert {"reveal_and_scan", "goal_visible", "fog", "classes", "fraction", "device"} <= set(members)
    for name, cov in backends.items():
        assert isinstance(cov, Coverage), name
        for m in members:
            want = vars(Coverage)[m]
            if callable(want) and not isinstance(want, property):
                got = inspect.signature(getattr(type(cov), m))
                assert got.parameters.keys() == inspect.signature(want).parameters.keys(), (name, m)
                assert [p.default for p in got.parameters.values()] == \
                    [p.default for p in inspect.signature(want).parameters.values()], (name, m)


def test_the_backends_agree_through_the_interface(backends, plans):
    rng = np.random.default_rng(4)
    rooms = [p.room_indices()[0] for p in plans]
    xy = np.array([p.sample_point(r, rng) for p, r in zip(plans, rooms)])
    pose = (xy[:, 0], xy[:, 1], np.array([0.3, -1.2]), np.array([0, 0]))
    out = {}
    for name, cov in backends.items():
        cov.reset()
        args = pose if cov.device is None else [torch.as_tensor(v) for v in pose]
        new, scan = cov.reveal_and_scan(*args, num_rays=8)
        host = cov.device is None
        assert isinstance(new, np.ndarray) == host and isinstance(cov.fraction, np.ndarray) == host
        assert tuple(cov.fog.shape) == tuple(cov.classes.shape) == (2, 2) + tuple(cov.shapes.max(0))
        out[name] = (np.asarray(new), np.asarray(scan), np.asarray(cov.fog), np.asarray(cov.fraction))
    for name in ("native", "torch", "torch-torch"):
        tol = 0 if name == "native" else 0.01  # bit for bit; float32 at cell edges
        np.testing.assert_allclose(out[name][0], out["reference"][0], rtol=tol, atol=0)
        np.testing.assert_allclose(out[name][1], out["reference"][1], atol=1e-3 if tol else 0)
        assert (out[name][2] != out["reference"][2]).mean() <= tol
    with pytest.raises(ValueError):  # the host fog is a read-only view
        backends["reference"].fog[0, 0, 0, 0] = 1


def test_make_coverage_refuses_torch_options_on_the_host_and_bad_arguments_everywhere(plans):
    with pytest.raises(ValueError, match="torch path"):
        make_coverage(plans, compile=True)
    with pytest.raises(ValueError, match="torch path"):
        make_coverage(plans, dense=True)
    for device in (None, "cpu"):
        with pytest.raises(ValueError, match="fov_deg"):
            make_coverage(plans, fov_deg=0.0, device=device)
        with pytest.raises(ValueError, match="sensor_height"):
            make_coverage(plans, sensor_height=10.0, device=device)
        with pytest.raises(ValueError, match="FloorPlan"):
            make_coverage(["not a plan"], device=device)


def test_the_old_name_still_builds_every_backend_and_warns(plans):
    from cvm_bench.coverage.fog import BatchedCoverage  # where the room-coverage task imports it from

    with pytest.warns(DeprecationWarning, match="make_coverage"):
        host = BatchedCoverage(plans, cell_size=0.05, fov_deg=90.0, max_range=5.0, device=None)
    with pytest.warns(DeprecationWarning):
        slow = BatchedCoverage(plans, native=False)
    with pytest.warns(DeprecationWarning):
        dev = BatchedCoverage(plans, device="cpu")
    assert type(host) is NativeCoverage and type(slow) is ReferenceCoverage and type(dev) is TorchCoverage
    # isinstance(x, BatchedCoverage): "is it the host reference?", as the old class answered it
    assert isinstance(host, BatchedCoverage) and isinstance(slow, BatchedCoverage) and not isinstance(dev, BatchedCoverage)
    assert issubclass(NativeCoverage, BatchedCoverage) and not issubclass(TorchCoverage, BatchedCoverage)
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="cell_size"):
        BatchedCoverage(plans, cell_size=math.nan, device="cpu")
