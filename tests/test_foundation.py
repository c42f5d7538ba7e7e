"""The real stack works here: package import, doctor (the ManiSkill CPU sim and its rendering, probed in
child processes), the lazy task registration, and what importing or collecting the tests costs."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest


def test_import_registers_package():
    import cvm_bench

    assert cvm_bench.__version__


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "cvm_bench", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_doctor_json_reports_usable_render_device():
    out = _cli("doctor", "--json")
    report = json.loads(out.stdout)  # one JSON object alone: the human report is on stderr
    assert "physx cpu" in out.stderr
    assert out.returncode == 0, out.stdout + out.stderr
    assert report["ok"] is True
    assert report["render_device"], report["vulkan_devices"]
    assert report["physx_cpu"]["ok"] and report["cpu_render"]["ok"]
    assert report["cpu_render"]["image_std"] > 1.0
    assert report["torch"]["version"] and report["mani_skill"] and report["sapien"]
    assert report["coverage_kernels"]["ok"], report["coverage_kernels"]
    assert report["torch_sim"]["ok"] and report["torch_sim"]["devices"] == ["cpu"], report["torch_sim"]


@pytest.mark.parametrize("argv", [["no-such-command"], ["doctor", "--no-such-flag"], []])
def test_cli_bad_usage_exits_2(argv, capsys):
    from cvm_bench.commands import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "usage:" in capsys.readouterr().err


def test_doctor_without_vulkan_says_what_is_missing_and_how_to_fix(monkeypatch, capsys):
    """In this process: doctor's probes are child processes, which inherit the missing Vulkan driver.

    (The CPU render path itself is doctor's ``cpu_render`` probe, checked by the test above.)"""
    from cvm_bench.commands import main

    monkeypatch.setenv("VK_ICD_FILENAMES", "/nonexistent/icd.json")
    monkeypatch.setenv("VK_DRIVER_FILES", "/nonexistent/icd.json")
    assert main(["doctor", "--json"]) == 1
    captured = capsys.readouterr()
    report, out = json.loads(captured.out), captured.err
    assert report["ok"] is False and report["render_device"] is None and not report["cpu_render"]["ok"]
    assert any("setup_vulkan.sh" in p for p in report["problems"])
    assert "PROBLEMS" in out


def test_parse_vulkaninfo_names_the_missing_feature():
    from cvm_bench.commands.doctor import parse_vulkaninfo

    text = """Devices:
GPU0:
\tapiVersion        = 1.3.230
\tdeviceName        = llvmpipe (LLVM 15.0.6, 256 bits)
\tdriverInfo      = Mesa 22.3.6
\tVK_EXT_extended_dynamic_state                      : extension revision 1
\tindependentBlend                        = true
\tdescriptorBindingPartiallyBound                    = false
\ttimelineSemaphore = true
GPU1:
\tdeviceName        = Other GPU
\tindependentBlend                        = true
\tdescriptorBindingPartiallyBound                    = true
\ttimelineSemaphore = true
"""
    devs = parse_vulkaninfo(text)
    assert [d["name"] for d in devs] == ["llvmpipe (LLVM 15.0.6, 256 bits)", "Other GPU"]
    assert devs[0]["missing_for_sapien"] == ["descriptorBindingPartiallyBound"]
    assert devs[0]["driver"] == "Mesa 22.3.6"
    assert devs[1]["missing_for_sapien"] == ["VK_EXT_extended_dynamic_state"]


HEAVY = ("torch", "sapien", "mani_skill")


def _imports_after(code: str) -> list[str]:
    """Heavy modules a fresh interpreter has imported after running ``code``."""
    probe = f"{code}\nimport sys, json\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_coverage_and_package_import_no_simulator():
    assert _imports_after("import cvm_bench.coverage") == []
    assert _imports_after("import cvm_bench, gymnasium as gym; assert 'CVM-Grasp-v1' in gym.registry") == []


COLLECT_PROBE = """
import json, sys, pytest
rc = pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", *sys.argv[1:]])
print(json.dumps([int(rc), [m for m in ("sapien", "mani_skill") if m in sys.modules]]))
"""


def test_collecting_the_task_tests_imports_no_simulator():
    """The task tests are parametrised over the static LAZY_TASKS table (held equal to ManiSkill's registry
    below), so collecting them, e.g. to pick one test or to start a parallel worker, loads no SAPIEN."""
    files = ["tests/tasks/test_conformance.py", "tests/tasks/test_manipulation.py"]
    out = subprocess.run([sys.executable, "-c", COLLECT_PROBE, *files], capture_output=True, text=True,
                         timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    rc, heavy = json.loads(out.stdout.strip().splitlines()[-1])
    assert rc == 0 and heavy == [], out.stdout[-2000:]


def test_lazy_task_table_equals_maniskill_registry():
    from mani_skill.utils.registration import REGISTERED_ENVS

    from cvm_bench.tasks import LAZY_TASKS, task_ids

    ids = task_ids()
    assert sorted(ids) == sorted(LAZY_TASKS)
    for uid, (module, steps) in LAZY_TASKS.items():
        spec = REGISTERED_ENVS[uid]
        assert spec.cls.__module__ == module, uid
        assert spec.max_episode_steps == steps, uid
        # after the hand-over gymnasium holds ManiSkill's own spec, with the same horizon
        assert gym.registry[uid].max_episode_steps == steps


def test_lazy_make_equals_registered_make():
    """The first gym.make (lazy entry point) builds the same wrapper stack and horizon as a later one."""
    probe = """
import gymnasium as gym, cvm_bench, json
a = gym.make("CVM-Grasp-v1", obs_mode="state")
b = gym.make("CVM-Grasp-v1", obs_mode="state")
c = gym.make("CVM-Grasp-v1", obs_mode="state", max_episode_steps=7)
print(json.dumps([str(a), str(b), a._max_episode_steps, b._max_episode_steps, c._max_episode_steps]))
"""
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    a, b, na, nb, nc = json.loads(out.stdout.strip().splitlines()[-1])
    assert a == b == "<TimeLimitWrapper<OrderEnforcing<GraspEnv<CVM-Grasp-v1>>>>"
    assert na == nb == 100 and nc == 7


def test_doctor_names_a_missing_physx_gpu_library_without_trying_the_gpu(tmp_path, monkeypatch):
    """With CUDA but without SAPIEN's PhysX GPU library, doctor says where it goes and how to stage it offline,
    and never creates a physx_cuda env (which would try a download and fail deep inside SAPIEN)."""
    from cvm_bench.commands import doctor

    monkeypatch.setenv("HOME", str(tmp_path))
    lib = doctor.physx_gpu_library()
    assert lib["path"].startswith(str(tmp_path / ".sapien" / "physx")) and lib["path"].endswith("libPhysXGpu_64.so")
    assert not lib["present"] and lib["url"].startswith("https://github.com/sapien-sim/physx-precompiled/releases/")

    def probe():
        raise AssertionError("the GPU probe ran without the library")

    v = doctor.physx_gpu_verdict(True, probe)
    assert v["ok"] is False and lib["path"] in v["error"] and "unzip it into" in v["error"] and lib["url"] in v["error"]
    assert doctor.physx_gpu_verdict(False, probe)["error"] == "no CUDA device visible to torch"
    # staged: the probe decides
    p = tmp_path / lib["path"].split(str(tmp_path) + "/", 1)[1]
    p.parent.mkdir(parents=True)
    p.write_bytes(b"")
    assert doctor.physx_gpu_verdict(True, lambda: (True, "")) == {"ok": True, "error": None,
                                                                 "library": {**lib, "present": True}}


def test_doctor_plan_estimates_a_runs_memory_and_warns_past_the_device(capsys):
    from cvm_bench.commands import main

    argv = ["doctor", "--plan", "CVM-RoomCoverage-Easy-v1", "--obs-mode", "egocentric", "--set", "sim_backend=torch",
            "--json"]
    assert main([*argv, "--num-envs", "64"]) == 0
    est = json.loads(capsys.readouterr().out)
    # egocentric: 39 float32 per observation, kept twice (obs, next obs), a discrete action, log-prob, one value,
    # reward, three flags
    assert est["obs_shapes"] == {"state": [39]} and est["per_transition"] == 39 * 4 + 39 * 2 + 8 + 8 + 4 + 4 + 4 + 3  # obs once, half as many finals + index
    assert est["parts"]["rollout"] == est["num_steps"] * 64 * est["per_transition"]
    assert est["parts"]["mixture buffer"] > 0 and est["parts"]["model"] > 0 and est["warning"] is None
    assert est["parts"]["per-env state"] >= 64 * 32 * 32 * 4  # CVM's covariance per env (d = 32)
    assert main([*argv, "--num-envs", "100000000"]) == 0
    captured = capsys.readouterr()
    big = json.loads(captured.out)
    assert big["warning"] and "exceeds 90%" in big["warning"] and "WARNING" in captured.err
    assert main(["doctor", "--plan", "CVM-Nope-v1"]) == 2
