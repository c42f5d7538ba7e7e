import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")

pytest_plugins = ("pytester",)  # tests/agents/test_registry_cleanup.py runs a small session of its own


def _has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:  # noqa: BLE001
        return False


# Under pytest-xdist's --dist loadgroup (the Makefile's) a test file is one unit of work, so a module
# fixture (a suite run, a training run) is built once; the offline files are one unit between them, so the
# session's solver datasets (tests/offline/conftest.py) are collected once. tryfirst: before xdist reads
# the groups.
SHARED_GROUPS = {"offline": Path(__file__).parent / "offline"}


# The longest files (subprocess training runs, a suite run, a solver video: a minute or more each) start
# first, so that the two workers do not end with one of them alone on a long file.
LONG_FIRST = ("agents/test_determinism.py", "suites/test_runner.py", "test_solve_cli.py", "tasks/test_conformance.py",
              "agents/test_vec_seeding.py", "agents/test_vec_tasks.py")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    root = Path(__file__).parent
    rank = {root / name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path, len(rank)))  # stable: the rest keep their order
    if getattr(config.option, "loadgroup", False):  # set in the workers of --dist loadgroup
        for item in items:
            if item.get_closest_marker("xdist_group") is None:
                group = next((g for g, d in SHARED_GROUPS.items() if d in item.path.parents), str(item.path))
                item.add_marker(pytest.mark.xdist_group(group))
    if _has_cuda():
        return
    skip_gpu = pytest.mark.skip(reason="needs an NVIDIA GPU (physx_cuda); this machine has none")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


# --- unmarked tests on the CPU -------------------------------------------------------------------------
# sim_backend="auto" / device="auto" mean CUDA wherever it exists; the determinism, runner and CLI tests assert
# what holds on the CPU sim. So every test not marked gpu runs with CVM_BENCH_AUTO_DEVICE=cpu (inherited by the
# subprocesses it starts); a gpu test sees "auto" as a user does.
@pytest.fixture(autouse=True)
def _auto_means_cpu(request, monkeypatch):
    from cvm_bench.devices import AUTO_ENV

    if request.node.get_closest_marker("gpu") is None:
        monkeypatch.setenv(AUTO_ENV, "cpu")
    else:
        monkeypatch.delenv(AUTO_ENV, raising=False)


# --- one SAPIEN render engine per test process --------------------------------------------------------
# SAPIEN tears its render engine down when the last render system dies, and the next env that renders
# sets it up again: ~8 s of lavapipe set-up on the CPU, paid by every test that builds a camera and lets
# it go. A render system held for the session keeps the engine (measured: a 16 px Grasp rgb env's test
# 10.7 s -> 3.4 s). Made once SAPIEN is imported (never at collection, never in a test that does not use
# it), on the CPU render device that ManiSkill falls back to here; not on a CUDA machine, where ManiSkill
# renders on the GPU and SAPIEN takes one render device per process.
_RENDER_KEEPER: list = []


def _keep_render_engine() -> None:
    if _RENDER_KEEPER or "sapien" not in sys.modules or _has_cuda():
        return
    sapien = sys.modules["sapien"]
    try:
        _RENDER_KEEPER.append(sapien.render.RenderSystem(sapien.Device("cpu")))
    except Exception:  # noqa: BLE001 (no Vulkan device: the tests that render say so themselves)
        _RENDER_KEEPER.append(None)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    _keep_render_engine()
    yield
    _keep_render_engine()


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``):
    tiny matrices and small batches, where a second thread only adds synchronisation (badly so on a loaded
    2-core machine). Imports torch only when a module asks for it."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# --- intrinsic methods that test modules register --------------------------------------------------
# A test module may ``@register`` its own methods (tests/agents/test_ppo.py: "test-probe", ...). They
# are registered when pytest imports the module, at collection, so without this they would sit in
# the registry for the whole session: every later ``names()`` (a parametrisation, a "valid names"
# message) would see them. Each module's own registrations are taken out right after its import and
# put back only while that module's tests run (``_module_registrations``).
REGISTRY_MODULE = "cvm_bench.agents.intrinsic.registry"
STASHED: dict[str, dict[str, tuple]] = {}  # test module file -> {method name: registry entry}


def _registry() -> dict | None:
    """The method registry, if anything has imported it yet (this conftest never imports torch)."""
    mod = sys.modules.get(REGISTRY_MODULE)
    return None if mod is None else mod._REGISTRY


def foreign_entries(registry: dict) -> dict[str, tuple]:
    """The entries whose class is not defined in the cvm_bench package: a test's own methods."""
    return {name: entry for name, entry in registry.items() if not entry[0].__module__.startswith("cvm_bench.")}


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    yield  # collecting a Module imports it: its @register lines run now
    if not isinstance(collector, pytest.Module) or (registry := _registry()) is None:
        return
    added = foreign_entries(registry)
    if added:
        STASHED.setdefault(str(collector.path), {}).update(added)
        for name in added:
            del registry[name]


@pytest.fixture(scope="module", autouse=True)
def _module_registrations(request):
    """The module's own methods are registered while its tests run, and removed after them."""
    own = STASHED.get(str(request.path), {})
    registry = _registry()
    if not own or registry is None:
        yield
        return
    registry.update(own)
    yield
    for name in own:
        registry.pop(name, None)
    left = foreign_entries(registry)
    assert not left, f"test methods outlived their module in the intrinsic registry: {sorted(left)}"
