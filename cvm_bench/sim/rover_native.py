"""The rover's motion (:meth:`cvm_bench.sim.rover_dynamics.RoverDynamics.step`) as a C kernel for the CPU.

The torch model runs a few hundred small tensor ops per substep, five substeps per control step: on the CPU
that is tens of milliseconds per control step at any N up to a thousand or so, nearly all of it per-op
overhead. ``rover_native.c`` does the same control step as one loop over the envs, each a scalar loop over
its reachable boxes, slabs and ramps, with the torch code's formulas in float32 and in its order of operations
(that file says what else it reproduces: torch's summation order and its tie-breaks). So the two paths agree
to float32 rounding (transcendental functions differ in the last bit; most envs stay bit-equal for hundreds
of steps), which ``tests/sim/test_rover_native.py`` holds them to over long rollouts on every tier.

:func:`native_step` is the hook: ``native_step(dyn, cmd)`` advances a CPU :class:`RoverDynamics` by one
control step with the kernel, writing ``dyn.qpos`` / ``dyn.qvel`` in place, and returns True; it returns
False (the caller runs the torch code) when the kernel is unavailable, ``dyn`` is not on the CPU, or the
model's code is not the one the kernel was checked against (:data:`MODEL_FINGERPRINT`: a hash of the torch
code it ports, so that a changed formula falls back to torch with a warning instead of diverging). It reads
the model's tables by name at every call (``set_plans`` replaces them) and stops with an error naming any
attribute it no longer finds, rather than guess.

The constants reach C as torch sees them: a Python scalar in a tensor op rounds to float32 once, so
:data:`CONSTS` are the torch code's Python expressions (``rad * rad``, ``dt / kx`` ...), evaluated in double
and rounded once.

Bindings follow :mod:`cvm_bench.coverage.native`: :data:`SIGNATURES` declares the exported function's
parameters (checked against the prototype in ``rover_native.c`` on load, and CONSTS against its
``enum Const``), calls go through its typed keyword-only :class:`~cvm_bench.coverage.native.Kernel` (dtype /
layout / writability checks), the source is compiled on first use with ``$CC`` (else ``cc``) into
``$CVM_BENCH_CACHE/native``, named by a hash of the source, the flags and the platform.
``CVM_BENCH_NATIVE=0`` disables it; without a compiler :func:`load` returns None (a warning says why, once).
Nothing is downloaded.
"""

from __future__ import annotations

import ast
import ctypes
import hashlib
import importlib
import inspect
import math
import operator
import re
import sys
import textwrap
import warnings
import weakref
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from cvm_bench.coverage.native import (
    Array,
    BindingError,
    Bound,
    Kernel,
    KernelLibrary,
    compare_signatures,
    compile_library,
    compiler,
    disabled,
    library_file,
    load_once,
)

__all__ = ["CONSTS", "FLAGS", "MODEL_FINGERPRINT", "SIGNATURES", "check_signatures", "compiler", "disabled",
           "library_path", "load", "model_fingerprint", "native_step", "source"]

FLAGS = ("-O2", "-std=c99", "-ffp-contract=off", "-fno-math-errno", "-shared", "-fPIC")
"""No -ffast-math, no -march, no FMA contraction: every float operation rounds as torch's does (-fno-math-errno
only lets sqrtf be one instruction, with the same result)."""

_i64, _f32, _u8 = ctypes.c_int64, ctypes.c_float, ctypes.c_uint8


def _in(t) -> Array:
    return Array(t, False, ctypes.POINTER(t))


def _out(t) -> Array:
    return Array(t, True, ctypes.POINTER(t))


CONSTS = ("rad", "rad2", "height", "touch", "clearance", "step_height", "dt", "h_it", "kx", "ky", "kw", "mass_x",
          "force_limit", "weight_g", "g_dt", "ff_ring", "ring_n", "dt_kx", "wall_friction", "wall_lever",
          "wall_travel", "vertex_lever", "ramp_vertex_lever", "vertex_phase", "vstep", "vhalf", "two_pi", "four_pi",
          "cell")
"""The float constants in rover_step's ``consts``, in the order of rover_native.c's ``enum Const`` (checked on
load); :func:`_scalars` computes each."""

SIGNATURES: dict[str, tuple[type | None, tuple[tuple[str, type | Array], ...]]] = {
    "rover_step": (_i64, (
        ("N", _i64), ("substeps", _i64), ("iterations", _i64), ("vec_width", _i64), ("qpos", _out(_f32)),
        ("qvel", _out(_f32)), ("cmd", _in(_f32)), ("origin", _in(_f32)), ("grid", _in(_i64)),
        ("cell_base", _in(_i64)), ("cell_rows", _i64), ("wall_cells", _in(_i64)), ("BW", _i64),
        ("walls", _in(_f32)), ("M", _i64), ("slab_cells", _in(_i64)), ("BS", _i64), ("slabs", _in(_f32)),
        ("S", _i64), ("supports", _i64), ("R", _i64), ("ramp_ay", _in(_u8)), ("ramp_up", _in(_u8)),
        ("ramp", _in(_f32)), ("drive_r", _in(_f32)), ("drive_lim", _in(_f32)), ("ring_x", _in(_f32)),
        ("ring_y", _in(_f32)), ("K", _i64), ("consts", _in(_f32)), ("n_consts", _i64), ("work", _out(_f32)),
        ("work_len", _i64), ("iwork", _out(_i64)), ("iwork_len", _i64))),
}

_RAMP_COLS = ("s0", "s1", "u0", "u1", "zl", "zh", "slope", "edge")  # the planes of rover_step's ramp (8, R, N)


def source() -> str:
    """The C source, ``rover_native.c`` of this package (shipped as package data)."""
    return resources.files(__package__).joinpath("rover_native.c").read_text()


def check_signatures(src: str) -> None:
    """Raise :class:`~cvm_bench.coverage.native.BindingError` unless :data:`SIGNATURES` declares exactly the
    exported functions of ``src`` with their return types and parameters (names, types, directions, order),
    and ``enum Const`` lists :data:`CONSTS` in order."""
    enum = re.search(r"enum\s+Const\s*\{([^}]*)\}", re.sub(r"/\*.*?\*/", " ", src, flags=re.S))
    names = [n.strip().lower() for n in enum.group(1).split(",") if n.strip()] if enum else []
    if names != [*CONSTS, "n_consts"]:
        raise BindingError(f"rover_native.c's enum Const lists {names}, the bindings' CONSTS {list(CONSTS)} "
                           f"(then n_consts)")
    compare_signatures("rover_native.c", src, SIGNATURES)


class Kernels(KernelLibrary):
    """The loaded library: one :class:`~cvm_bench.coverage.native.Kernel` per function of :data:`SIGNATURES`."""

    signatures = SIGNATURES
    rover_step: Kernel


_state: dict = {}


def library_path() -> Path:
    """Where the compiled library of this source, flags and platform lives (it may not exist yet)."""
    return library_file("rover", source(), FLAGS)


def load() -> Kernels | None:
    """The kernel, compiled on first use; None when disabled (``CVM_BENCH_NATIVE=0``) or when it cannot be
    built (a warning says why, once per process). Raises BindingError when the bindings and the C disagree."""
    def build() -> Kernels:
        path = library_path()
        if not path.exists():
            compile_library(path, source(), "rover_native.c", FLAGS)
        return Kernels(ctypes.CDLL(str(path)), path)

    return load_once(_state, lambda: check_signatures(source()), build,
                     "cvm_bench.sim.rover_native: the C kernel is not available ({}); the rover's motion runs "
                     "its torch code, ~10-100x slower on the CPU")


# ---------------------------------------------------------------------------------------------- the hook
# what step() reads off the model, by name at every call: the tables (replaced by set_plans, never edited in
# place), the constants, the state
_TABLES = ("params", "substeps", "dt", "_keff", "_r", "_lim", "_ring", "_origin", "_grid", "_cell_base",
           "_wall_cells", "_wall_planes", "_slab_cells", "_slab_planes", "_supports", "_ramp")
_get_tables = operator.attrgetter(*_TABLES)
_MODULE_NAMES = ("_CELL", "_RING", "ROVER_RADIUS", "ROVER_HEIGHT")  # the torch module's constants step() uses
_PARAMS = ("iterations", "mass_x", "force_limit", "mass_z", "gravity", "clearance", "step_height", "floor_friction",
           "wall_friction", "wall_lever", "sides", "vertex_lever", "ramp_vertex_lever", "vertex_phase")


def _missing(what: str) -> AttributeError:
    return AttributeError(f"rover_native.native_step needs {what}, which this RoverDynamics does not have: the torch "
                          f"model changed; update cvm_bench/sim/rover_native.py and rover_native.c to its new step()")


def _read(dyn) -> tuple:
    """The objects of _TABLES, read off dyn (an error names the first one it lacks)."""
    try:
        return _get_tables(dyn)
    except AttributeError:
        for name in _TABLES:
            if not hasattr(dyn, name):
                raise _missing(f"RoverDynamics.{name}") from None
        raise


def _module_constants(dyn) -> dict:
    """_CELL, _RING, ROVER_RADIUS, ROVER_HEIGHT of the module that defines dyn's class (or a base's)."""
    for cls in type(dyn).__mro__:
        mod = sys.modules.get(cls.__module__)
        if mod is not None and all(hasattr(mod, n) for n in _MODULE_NAMES):
            return {n: getattr(mod, n) for n in _MODULE_NAMES}
    raise _missing(f"the module constants {', '.join(_MODULE_NAMES)} (next to the RoverDynamics class)")


def _scalars(a: dict, mod: dict) -> dict:
    """The float constants of rover_step, each the torch code's Python expression (see the module docstring)."""
    p = a["params"]
    for n in _PARAMS:
        if not hasattr(p, n):
            raise _missing(f"DriveParams.{n}")
    rad, dt = mod["ROVER_RADIUS"], a["dt"]
    kx, ky, kw = a["_keff"]
    step = 2 * math.pi / p.sides
    return dict(
        rad=rad, rad2=rad * rad, height=mod["ROVER_HEIGHT"], touch=rad + 1e-3, clearance=p.clearance,
        step_height=p.step_height, dt=dt, h_it=dt / p.iterations, kx=kx, ky=ky, kw=kw, mass_x=p.mass_x,
        force_limit=p.force_limit, weight_g=p.mass_z * p.gravity, g_dt=p.gravity * dt,
        ff_ring=p.floor_friction / mod["_RING"], ring_n=float(mod["_RING"]), dt_kx=dt / kx,
        wall_friction=p.wall_friction, wall_lever=p.wall_lever, wall_travel=dt / kx + p.wall_lever ** 2 * dt / kw,
        vertex_lever=p.vertex_lever, ramp_vertex_lever=p.ramp_vertex_lever, vertex_phase=p.vertex_phase,
        vstep=step, vhalf=step / 2, two_pi=2 * math.pi, four_pi=4 * math.pi, cell=mod["_CELL"])


def _versions(a: dict) -> tuple:
    """What an identity check of the tables misses: the values of _keff (a list), dt and substeps, and the versions
    of the tensors this module copies rather than points at (the ramp planes, stacked once)."""
    ramp = a["_ramp"]
    return (tuple(a["_keff"]), a["dt"], a["substeps"], *(t._version for t in (ramp or {}).values()))


def _vec_width() -> int:
    """torch's float vector width on this CPU: the order of its sums (rover_native.c, tsum)."""
    return 16 if torch.backends.cpu.get_cpu_capability().upper().startswith("AVX512") else 8


def _table(t, dtype, what: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise _missing(f"{what} as a tensor (got {type(t).__name__})")
    return t.to(device="cpu", dtype=dtype).contiguous()


def _bind(lib: Kernels, a: dict, mod: dict, n: int) -> Bound:
    """The kernel call with the model's tables and constants fixed (converted once per layout); the Bound keeps
    the arrays its pointers point into alive."""
    i64, f32 = torch.int64, torch.float32
    p = a["params"]
    wall_cells, slab_cells = _table(a["_wall_cells"], i64, "_wall_cells"), _table(a["_slab_cells"], i64, "_slab_cells")
    walls, slabs = _table(a["_wall_planes"], f32, "_wall_planes"), _table(a["_slab_planes"], f32, "_slab_planes")
    origin, grid = _table(a["_origin"], f32, "_origin"), _table(a["_grid"], i64, "_grid")
    cell_base = _table(a["_cell_base"], i64, "_cell_base")
    ring_x, ring_y = (_table(r, f32, "_ring").reshape(-1) for r in a["_ring"])
    r3, lim3 = _table(a["_r"], f32, "_r").reshape(-1), _table(a["_lim"], f32, "_lim").reshape(-1)
    if walls.shape[0] != 6 or slabs.shape[0] != 5 or wall_cells.shape[0] != slab_cells.shape[0]:
        raise _missing("_wall_planes (6, M), _slab_planes (5, S) and cell tables of equal rows")
    if origin.shape != (n, 2) or grid.shape != (n, 2) or cell_base.shape != (n,) or r3.numel() != 3 or \
            lim3.numel() != 3 or ring_x.shape != ring_y.shape:
        raise _missing(f"per-env tables of {n} rows (_origin, _grid, _cell_base) and 3 drive constants (_r, _lim)")
    ramp = a["_ramp"]
    if ramp is None:
        n_ramps, ay, up, planes = 0, None, None, None
    else:
        for k in ("ay", "up", *_RAMP_COLS):
            if k not in ramp:
                raise _missing(f"RoverDynamics._ramp[{k!r}]")
        n_ramps = int(ramp["s0"].shape[0])
        ay, up = (_table(ramp[k], torch.bool, f"_ramp[{k!r}]").view(torch.uint8) for k in ("ay", "up"))
        planes = torch.stack([_table(ramp[k], f32, f"_ramp[{k!r}]") for k in _RAMP_COLS]).contiguous()
        if planes.shape != (8, n_ramps, n) or ay.shape != (n_ramps, n) or up.shape != (n_ramps, n):
            raise _missing(f"_ramp tables of shape (R, {n})")
    bw, bs, k = int(wall_cells.shape[1]), int(slab_cells.shape[1]), int(ring_x.numel())
    work = np.zeros(14 * bw + 5 * bs + 3 * k, np.float32)
    iwork = np.zeros(max(bw, 1), np.int64)
    named = _scalars(a, mod)
    consts = np.array([named[c] for c in CONSTS], np.float32)  # each rounded once from its double, as torch does
    bound = lib.rover_step.bind(
        N=n, substeps=int(a["substeps"]), iterations=int(p.iterations), vec_width=_vec_width(), origin=origin,
        grid=grid, cell_base=cell_base, cell_rows=int(wall_cells.shape[0]),
        wall_cells=wall_cells, BW=bw, walls=walls, M=int(walls.shape[1]), slab_cells=slab_cells, BS=bs, slabs=slabs,
        S=int(slabs.shape[1]), supports=int(bool(a["_supports"])), R=n_ramps, ramp_ay=ay, ramp_up=up, ramp=planes,
        drive_r=r3, drive_lim=lim3, ring_x=ring_x, ring_y=ring_y, K=k, work=work, work_len=int(work.size),
        iwork=iwork, iwork_len=int(iwork.size), consts=consts, n_consts=len(CONSTS))
    return bound


# ---------------------------------------------------------------------------------------------- the model it ports
_MODEL_CODE = ("_plan_tables", "RoverDynamics.set_plans", "RoverDynamics.step", "RoverDynamics._drive",
               "RoverDynamics._support", "RoverDynamics._walls_at", "RoverDynamics._rescue",
               "RoverDynamics._vertex_torque", "RoverDynamics._contact_force", "RoverDynamics._push_out",
               "RoverDynamics._substep", "RoverDynamics._ramp_edge")
"""The torch code rover_native.c follows (its tables, formulas and order of operations)."""
MODEL_FINGERPRINT = "278f3ff1542d5990"
"""model_fingerprint() of the torch model rover_native.c was checked against (tests/sim/test_rover_native.py).
native_step refuses (warns once, returns False) a model whose code differs: after porting a change to the C and
passing that test, set this to the new ``model_fingerprint()``."""


def _strip(tree: ast.AST) -> ast.AST:
    """tree without docstrings, and without any statement (other than a definition) naming native_step / _native:
    the hook that calls this module is no formula."""
    defs = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)

    def hook(stmt) -> bool:
        return not isinstance(stmt, defs) and any(
            (isinstance(n, ast.Name) and n.id in ("native_step", "_native")) or
            (isinstance(n, ast.Attribute) and n.attr in ("native_step", "_native")) for n in ast.walk(stmt))

    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            if isinstance(node, (*defs, ast.Module)) and body and isinstance(body[0], ast.Expr) and \
                    isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
                body = body[1:]
            node.body = [b for b in body if not hook(b)] or [ast.Pass()]
    return tree


def model_fingerprint(module=None) -> str | None:
    """A hash of the torch model's code that rover_native.c follows (_MODEL_CODE of ``module``, default
    cvm_bench.sim.rover_dynamics): its syntax trees without docstrings, comments, layout or the native hook, so
    only a change of the code itself changes it. None when the source cannot be read (nothing to compare)."""
    if module is None:  # imported by name, not by an import statement: rover_dynamics imports this module
        module = importlib.import_module("cvm_bench.sim.rover_dynamics")
    parts = []
    for path in _MODEL_CODE:
        obj = module
        for name in path.split("."):
            obj = getattr(obj, name, None)
        if obj is None:
            parts.append(f"{path}: missing")
            continue
        try:
            src = textwrap.dedent(inspect.getsource(inspect.unwrap(obj)))
        except (OSError, TypeError):
            return None
        parts.append(f"{path}: {ast.dump(_strip(ast.parse(src)), annotate_fields=False)}")
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _model_checked(dyn) -> bool:
    """Whether dyn's class runs the torch code this kernel was checked against (the first answer per class kept)."""
    cls = type(dyn)
    ok = _checked.get(cls)
    if ok is None:
        mod = next((sys.modules.get(c.__module__) for c in cls.__mro__ if c.__name__ == "RoverDynamics"), None)
        got = model_fingerprint(mod) if mod is not None else None
        ok = got is None or got == MODEL_FINGERPRINT
        if not ok:
            warnings.warn(f"cvm_bench.sim.rover_native: the torch rover model's code changed (fingerprint {got}, the C "
                          f"kernel follows {MODEL_FINGERPRINT}); the rover's motion runs the torch code until "
                          f"rover_native.c is brought up to date (see MODEL_FINGERPRINT)", RuntimeWarning, stacklevel=3)
        _checked[cls] = ok
    return ok


_checked: dict = {}


class _Entry:
    """A model's bound call and what it was bound from (the objects themselves: ids stay theirs while held)."""

    __slots__ = ("bound", "n", "tables", "versions")

    def __init__(self, bound: Bound, n: int, tables: tuple, versions: tuple):
        self.bound, self.n, self.tables, self.versions = bound, n, tables, versions


_bound: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # dyn -> _Entry


def _state_tensor(dyn, name: str, n: int) -> torch.Tensor:
    """dyn.qpos / dyn.qvel as the kernel writes it: (n, 4) contiguous CPU float32 (replaced once if it was not)."""
    t = getattr(dyn, name, None)
    if not isinstance(t, torch.Tensor) or t.shape != (n, 4):
        raise _missing(f"RoverDynamics.{name} as an ({n}, 4) tensor")
    if t.dtype is not torch.float32 or not t.is_contiguous() or not t.is_cpu:
        t = t.to(device="cpu", dtype=torch.float32).contiguous()
        setattr(dyn, name, t)
    return t


def native_step(dyn, cmd) -> bool:
    """One control step of ``dyn`` (a CPU :class:`~cvm_bench.sim.rover_dynamics.RoverDynamics`) with the C
    kernel: ``cmd`` (N, 2) body-frame (v m/s, omega rad/s) as ``step`` takes it; ``dyn.qpos`` and
    ``dyn.qvel`` are written in place. False (nothing done: run the torch code) when ``dyn`` is not on the
    CPU or the kernel is unavailable."""
    dev = getattr(dyn, "device", None)
    if dev is None:
        raise _missing("RoverDynamics.device")
    if getattr(dev, "type", dev) != "cpu":
        return False
    lib = _state.get("lib", False)
    if lib is False or disabled():
        lib = load()
    if lib is None or not _model_checked(dyn):
        return False
    tables = _read(dyn)
    qpos = getattr(dyn, "qpos", None)
    n = int(qpos.shape[0]) if isinstance(qpos, torch.Tensor) and qpos.dim() == 2 else -1
    qpos, qvel = _state_tensor(dyn, "qpos", n), _state_tensor(dyn, "qvel", n)
    entry = _bound.get(dyn)
    a = None
    if entry is not None and entry.n == n and all(map(operator.is_, tables, entry.tables)):
        a = dict(zip(_TABLES, tables))
        if _versions(a) != entry.versions:
            entry = None
    else:
        entry = None
    if entry is None:
        a = a or dict(zip(_TABLES, tables))
        entry = _Entry(_bind(lib, a, _module_constants(dyn), n), n, tables, _versions(a))
        _bound[dyn] = entry
    if type(cmd) is not torch.Tensor or cmd.dtype is not torch.float32 or not cmd.is_cpu:
        cmd = torch.as_tensor(cmd, dtype=torch.float32, device="cpu")
    if cmd.numel() != 2 * n:  # what step() takes: any shape of N (v, omega) pairs
        raise ValueError(f"cmd: need {n} (v, omega) commands, got a tensor of shape {tuple(cmd.shape)}")
    rc = entry.bound(qpos=qpos, qvel=qvel, cmd=cmd if cmd.is_contiguous() else cmd.contiguous())
    if rc != 0:
        raise RuntimeError(f"rover_step returned {rc}: " + ("its work buffers or cell lists are empty or too small"
                           if rc == -1 else "a cell or box index lies outside the model's tables"))
    return True
