"""The C kernels of cvm_bench.coverage.native give each coverage path the same cells, areas and
distances, bit for bit, as that path's own numpy / torch code (NativeCoverage against ReferenceCoverage,
the torch path with and without them); their bindings match native.c and refuse a misplaced argument;
and a machine without them still works."""

import ctypes
import fnmatch
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cvm_bench.coverage import TIERS, FloorPlan, NativeCoverage, ReferenceCoverage, make_coverage, native
from cvm_bench.coverage.kernels import slab_distances

N_ENVS, N_STEPS = 24, 12


def random_poses(plans, rng, outside: int = 0):
    rooms = [int(rng.choice(p.room_indices(kind=None))) for p in plans]
    pts = np.array([p.sample_point(r, rng, margin=0.05) for p, r in zip(plans, rooms)])
    floor = np.array([p.rooms[r].floor for p, r in zip(plans, rooms)])
    yaw = rng.uniform(-math.pi, math.pi, len(plans))
    yaw[:3] = (0.0, math.pi / 2, -math.pi)  # axis-aligned rays: a cosine or sine of exactly zero
    if outside:  # sensors off their grid or outside the walls: the per-cell bounds checks
        x0, y0, x1, y1 = plans[0].bounds()
        pts[-outside:] = rng.uniform((x0 - 3, y0 - 3), (x1 + 3, y1 + 3), (outside, 2))
    return pts[:, 0], pts[:, 1], yaw, floor


def test_the_kernels_build_here():
    assert native.load() is not None, ("the C kernels did not build: install a C compiler (scripts/setup.sh "
                                       "does on Debian/Ubuntu) or set $CC")


@pytest.mark.parametrize("tier", list(TIERS))
def test_reference_gives_the_same_cells_with_and_without_the_kernels(tier):
    plans = [FloorPlan.generate(tier, s) for s in range(N_ENVS)]
    fast, slow = make_coverage(plans), make_coverage(plans, native=False)
    assert type(fast) is NativeCoverage and type(slow) is ReferenceCoverage
    rng = np.random.default_rng(1)
    for step in range(N_STEPS):
        pose = random_poses(plans, rng, outside=2 if step % 3 == 0 else 0)
        a, sa = fast.reveal_and_scan(*pose, num_rays=16)
        b, sb = slow.reveal_and_scan(*pose, num_rays=16)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(sa, sb)
        if step % 4 == 1:  # torch inputs take the general path (with the kernels), numpy the per-step one
            t = [torch.as_tensor(v) for v in random_poses(plans, rng)]
            a, sa = fast.reveal_and_scan(*t, num_rays=8, scan_fov_deg=120.0, scan_max_range=2.0)
            b, sb = slow.reveal_and_scan(*t, num_rays=8, scan_fov_deg=120.0, scan_max_range=2.0)
            assert isinstance(a, torch.Tensor) and torch.equal(a, b) and torch.equal(sa, sb)
            a, b = fast.reveal(*t[:3], t[3], fov_deg=200.0), slow.reveal(*t[:3], t[3], fov_deg=200.0)
            assert torch.equal(a, b)
    np.testing.assert_array_equal(fast.revealed, slow.revealed)
    np.testing.assert_array_equal(fast.revealed_cells, slow.revealed_cells)
    assert 0.05 < fast.fraction.mean() < 1.0
    # bad poses: the per-step path hands them to the general one, which names the bad value
    x, y, yaw, fl = random_poses(plans, rng, outside=2)
    for u, v in zip(fast.visible_cells(x, y, yaw, fl), slow.visible_cells(x, y, yaw, fl)):
        np.testing.assert_array_equal(u, v)
    for cov in (fast, slow):
        bad_floor = fl.copy()
        bad_floor[5] = 7
        with pytest.raises(ValueError, match="env 5: floor 7 is not in"):
            cov.reveal_and_scan(x, y, yaw, bad_floor)
        with pytest.raises(ValueError, match="non-finite"):
            cov.reveal_and_scan(np.where(np.arange(N_ENVS) == 2, np.nan, x), y, yaw, fl)
        with pytest.raises(ValueError, match="shape"):
            cov.reveal_and_scan(x[:-1], y[:-1], yaw[:-1], fl[:-1])
    far = x + 1e12  # finite but far off every grid: sees nothing, on both
    np.testing.assert_array_equal(fast.reveal_and_scan(far, y, yaw, fl)[0], slow.reveal_and_scan(far, y, yaw, fl)[0])
    np.testing.assert_array_equal(fast.revealed_cells, slow.revealed_cells)
    for i in (0, N_ENVS - 1):
        np.testing.assert_array_equal(fast.fog_state(i), slow.fog_state(i))
    # several poses of one env in one call (a replayed trajectory): a cell two poses see counts once
    fast.reset()
    slow.reset()
    pts = random_poses(plans, rng)
    envs = np.repeat(np.arange(4), 6)
    xs, ys = np.repeat(pts[0][:4], 6) + rng.normal(0, 0.05, 24), np.repeat(pts[1][:4], 6) + rng.normal(0, 0.05, 24)
    args = (envs, xs, ys, rng.uniform(-math.pi, math.pi, 24), np.repeat(pts[3][:4], 6))
    np.testing.assert_array_equal(fast.reveal_poses(*args, chunk=7), slow.reveal_poses(*args, chunk=7))
    np.testing.assert_array_equal(fast.revealed, slow.revealed)
    np.testing.assert_array_equal(fast.revealed_cells, slow.revealed_cells)
    assert fast.revealed_area_m2[:4].min() > 0
    # new plans for some envs (the maps, and the arrays the kernels were bound to, are rebuilt): still equal
    new = [FloorPlan.generate(tier, 100 + s) for s in range(3)]
    for cov in (fast, slow):
        cov.set_plans(new, env_idx=np.array([1, 5, 9]))
    for _ in range(2):
        pose = random_poses(fast.plans, rng)
        for u, v in zip(fast.reveal_and_scan(*pose, num_rays=4), slow.reveal_and_scan(*pose, num_rays=4)):
            np.testing.assert_array_equal(u, v)
    np.testing.assert_array_equal(fast.revealed_cells, slow.revealed_cells)
    np.testing.assert_array_equal(fast.fog, slow.fog)


@pytest.mark.parametrize("tier", ["1F6R-easy", "2F18R-hard"])
def test_torch_path_gives_the_same_cells_with_and_without_the_kernels(tier):
    plans = [FloorPlan.generate(tier, s) for s in range(N_ENVS)]
    fast = make_coverage(plans, device="cpu")
    slow = make_coverage(plans, device="cpu", native=False)
    assert fast._native is not None and slow._native is None
    rng = np.random.default_rng(2)
    for step in range(N_STEPS):  # sensors off their grid and outside the walls every third step
        pose = [torch.as_tensor(v) for v in random_poses(plans, rng, outside=3 if step % 3 == 0 else 0)]
        a, sa = fast.reveal_and_scan(*pose, num_rays=16)
        b, sb = slow.reveal_and_scan(*pose, num_rays=16)
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(sa, sb, rtol=0, atol=0)
        if step % 4 == 1:  # no scan, a full circle, a shorter range; then a pose far off (the kernel refuses
            # it and the torch code runs)
            for kw in (dict(fov_deg=360.0), dict(fov_deg=37.0, max_range=2.5)):
                torch.testing.assert_close(fast.reveal(*pose, **kw), slow.reveal(*pose, **kw), rtol=0, atol=0)
            far = [pose[0] + 1e10, *pose[1:]]
            for u, v in zip(fast.reveal_and_scan(*far, num_rays=4), slow.reveal_and_scan(*far, num_rays=4)):
                torch.testing.assert_close(u, v, rtol=0, atol=0)
        va = fast.goal_visible(pose[0] + 0.7, pose[1] - 0.4, pose[3], *pose)
        vb = slow.goal_visible(pose[0] + 0.7, pose[1] - 0.4, pose[3], *pose)
        for u, v in zip(va, vb):
            torch.testing.assert_close(u, v, rtol=0, atol=0)
    assert torch.equal(fast.fog, slow.fog) and torch.equal(fast.revealed_cells, slow.revealed_cells)
    assert 0.05 < float(fast.fraction.mean()) < 1.0


def test_slab_cast_is_the_torch_kernel_bit_for_bit():
    lib = native.load()
    g = torch.Generator().manual_seed(3)
    n, r, m = 40, 33, 9
    px, py = torch.rand(n, generator=g) * 10, torch.rand(n, generator=g) * 10
    ang = torch.rand(n, r, generator=g) * 2 * math.pi
    ang[:, :4] = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2])
    cos, sin = torch.cos(ang), torch.sin(ang)
    cos[:, 1], sin[:, 0] = 0.0, 0.0  # exactly axis-aligned
    lo = torch.rand(n, m, 2, generator=g) * 10
    boxes = torch.cat([lo, lo + torch.rand(n, m, 2, generator=g) * 2 + 0.01], -1)
    boxes[:, -2:] = math.nan  # padding rows of floors with fewer walls
    boxes[0, 0] = torch.tensor([float(px[0]) - 1, float(py[0]) - 1, float(px[0]) + 1, float(py[0]) + 1])  # inside
    out, work = torch.empty(n, r), torch.empty(2 * r)
    lib.slab_cast(P=n, R=r, M=m, px=px, py=py, cs=cos.contiguous(), sn=sin.contiguous(), boxes=boxes.contiguous(),
                  out=out, work=work)
    for per_box in (False, True):
        torch.testing.assert_close(out, slab_distances(px, py, cos, sin, boxes, per_box=per_box), rtol=0, atol=0)
    assert (out[0] == 0).all() and torch.isinf(out).any() and torch.isfinite(out).any()


def test_reveal_bins_never_touches_memory_outside_the_fog():
    """A visible cell whose flat index falls outside the fog (only if a hit disagrees with the geometry,
    e.g. a caller's stale hits) is skipped, not written: the kernel is memory-safe whatever its inputs."""
    lib = native.load()
    big = np.full(20, 2, dtype=np.uint8)  # the fog is big[4:12]; the rest is a guard that must stay 2
    fog = big[4:12]
    start = np.array([0, 3], np.int64)
    off = np.array([-5, 2, 10], np.int32)  # flat cells -4, 3, 11 from base 1: only 3 is inside the fog
    dist = np.array([0.1, 0.2, 0.3], np.float32)
    keys = dist.astype(np.float64)  # key mode, group 0: keys are the distances
    group, base, hit = np.zeros(1, np.int64), np.ones(1, np.int64), np.full(1, 1.0, np.float32)
    zeros32, on_grid, size = np.zeros(3, np.int32), np.zeros(1, np.int64), np.full(1, 100, np.int64)
    for key_mode in (False, True):
        fog[:] = 2
        new = np.zeros(1, np.int64)
        checks = dict(di=zeros32, dj=zeros32, ci=on_grid, cj=on_grid, h=size, w=size) if key_mode else \
            dict.fromkeys(("di", "dj", "ci", "cj", "h", "w"))
        lib.reveal_bins(P=1, B=1, group=group, hit=hit, hs=1, rng=5.0, stride=10.0, keys=keys if key_mode else None,
                        dist=None if key_mode else dist, start=start, off=off, base=base, **checks, fog=fog,
                        fog_len=fog.size, new_cells=new)
        assert new[0] == 1 and fog[3] == 0 and (np.delete(fog, 3) == 2).all()
        assert (big[:4] == 2).all() and (big[12:] == 2).all(), big


def test_without_the_kernels_coverage_still_works(monkeypatch, tmp_path):
    monkeypatch.setenv("CVM_BENCH_NATIVE", "0")
    assert native.load() is None
    plan = [FloorPlan.generate("1F6R-easy", 0)]
    assert type(make_coverage(plan)) is ReferenceCoverage and make_coverage(plan, device="cpu")._native is None
    with pytest.raises(RuntimeError, match="not available"):
        NativeCoverage(plan)
    # no compiler: one warning naming why, then the numpy / torch code
    monkeypatch.setenv("CVM_BENCH_NATIVE", "1")
    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setattr(native, "_state", {})
    with pytest.warns(RuntimeWarning, match="no-such-cc|not available"):
        assert native.load() is None
    cov = make_coverage(plan)
    assert type(cov) is ReferenceCoverage
    x, y = plan[0].sample_point(0, np.random.default_rng(0))
    assert cov.reveal([x], [y], [0.0])[0] > 0 and not list(tmp_path.glob("native/*.so"))


def test_the_library_is_compiled_once_into_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_state", {})
    lib = native.load()
    assert lib is not None and lib.path == native.library_path() and lib.path.parent == tmp_path / "native"
    monkeypatch.setattr(native, "_state", {})  # a new process: finds the library, compiles nothing

    def no_compile(path):
        raise AssertionError("compiled again")

    monkeypatch.setattr(native, "_compile", no_compile)
    assert native.load() is not None


def test_the_bindings_match_native_c():
    src = native.source()
    assert src == (Path(native.__file__).parent / "native.c").read_text()
    native.check_signatures(src)
    lib = native.load()
    for name, (ret, params) in native.SIGNATURES.items():
        fn = getattr(lib, name).fn
        assert fn.restype is ret and len(fn.argtypes) == len(params)
        for t, (_, spec) in zip(fn.argtypes, params):
            assert t is (spec.pointer if isinstance(spec, native.Array) else spec)  # typed, never c_void_p
            assert t is not ctypes.c_void_p


@pytest.mark.parametrize("edit, names", [
    (("const float *hit, int64_t hs,", "int64_t hs, const float *hit,"), "reveal_bins parameter 3"),  # moved
    (("int64_t hs, double rng,", "int64_t hs, float rng,"), "reveal_bins parameter 5"),  # retyped
    (("const double *ray_z,", "double *ray_z,"), "step_rays parameter 7"),  # lost its const
    (("float *out, float *work)", "float *out)"), "slab_cast takes 9"),  # removed
    (("int64_t *ci, int64_t *cj)\n{\n    for", "int64_t *ci, int64_t *j)\n{\n    for"), "step_rays parameter 28"),
    (("#include <math.h>", "#include <math.h>\nvoid extra(int64_t n) { (void)n; }"), "exports"),  # unbound
])
def test_a_one_sided_edit_of_native_c_stops_the_load(edit, names):
    src = native.source()
    assert edit[0] in src
    with pytest.raises(native.BindingError, match=names):
        native.check_signatures(src.replace(edit[0], edit[1], 1))


def test_a_misplaced_argument_fails_loudly():
    lib = native.load()
    fog, new = np.zeros(4, np.uint8), np.zeros(1, np.int64)
    group, start, off = np.zeros(1, np.int64), np.array([0, 1], np.int64), np.zeros(1, np.int32)
    hit, base = np.ones(1, np.float32), np.zeros(1, np.int64)
    args = dict(P=1, B=1, group=group, hit=hit, hs=1, rng=5.0, stride=10.0, keys=None, dist=np.zeros(1, np.float32),
                start=start, off=off, base=base, di=None, dj=None, ci=None, cj=None, h=None, w=None, fog=fog,
                fog_len=fog.size, new_cells=new)
    lib.reveal_bins(**args)
    assert new[0] == 0 and fog[0] == 0
    with pytest.raises(TypeError, match="float32"):  # an array of the wrong dtype
        lib.reveal_bins(**{**args, "hit": np.ones(1)})
    with pytest.raises(TypeError, match="writable"):  # a read-only output
        ro = np.zeros(1, np.int64)
        ro.flags.writeable = False
        lib.reveal_bins(**{**args, "new_cells": ro})
    with pytest.raises(TypeError, match="C-contiguous"):
        lib.reveal_bins(**{**args, "fog": np.zeros(8, np.uint8)[::2]})
    with pytest.raises(TypeError, match="torch.int64"):
        lib.reveal_bins(**{**args, "base": torch.zeros(1, dtype=torch.int32)})
    with pytest.raises(TypeError, match="missing arguments \\['fog_len'\\]"):
        lib.reveal_bins(**{k: v for k, v in args.items() if k != "fog_len"})
    with pytest.raises(TypeError, match="'hits'"):
        lib.reveal_bins(**args, hits=hit)
    # positional calls of the typed ctypes function: an integer for a pointer or a pointer for an integer
    ptr = [lib.reveal_bins.bind(**args).args]
    swapped = list(ptr[0])
    swapped[3], swapped[4] = swapped[4], swapped[3]  # hit <-> hs
    with pytest.raises(ctypes.ArgumentError):
        lib.reveal_bins.fn(*swapped)
    bound = lib.reveal_bins.bind(**{k: v for k, v in args.items() if k not in ("hit", "new_cells")})
    bound(hit=hit, new_cells=new)
    with pytest.raises(TypeError, match="already bound"):
        bound(hit=hit, new_cells=new, fog=fog)
    with pytest.raises(TypeError, match="no parameter 'fog' left"):
        bound.bind(fog=fog)


def test_native_c_ships_as_package_data():
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    root = Path(__file__).resolve().parents[2]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["cvm_bench"]
    assert any(fnmatch.fnmatch("coverage/native.c", p) for p in patterns), patterns
