"""``cvm-bench doctor``: which simulation and rendering backends work on this machine, and why not.

Every probe that can crash the interpreter (Vulkan, PhysX) runs in a child
process with a timeout, so doctor itself never crashes.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

# SAPIEN 3.0 accepts a Vulkan device only with these features and extensions.
SAPIEN_VK_FEATURES = ("independentBlend", "descriptorBindingPartiallyBound", "timelineSemaphore")
SAPIEN_VK_EXTENSIONS = ("VK_EXT_extended_dynamic_state",)

FIX_LAVAPIPE = (
    "install Mesa's CPU Vulkan driver (lavapipe, Mesa >= 25): run `sudo bash scripts/setup_vulkan.sh` "
    "from the cvm-bench checkout (Debian 12 takes it from bookworm-backports; Debian 13: "
    "`sudo apt-get install mesa-vulkan-drivers libvulkan1`)"
)


def add_parser(sub) -> None:
    p = sub.add_parser("doctor", help="report which sim/render backends work here, and why not")
    p.add_argument("--json", action="store_true", help="print one JSON object alone on stdout (the report goes to stderr)")
    p.add_argument("--timeout", type=float, default=180.0, help="seconds per probe (child process)")
    p.add_argument("--plan", default=None, metavar="TASK",
                   help="instead of the probes: the memory a training run of TASK will need (rollout, mixture "
                        "buffer, model, per-env state), against the device's; with --num-envs, --obs-mode, --method, "
                        "--set KEY=VALUE (as train)")
    p.add_argument("--num-envs", type=int, default=None, help="--plan: parallel envs (default: the trainer's)")
    p.add_argument("--obs-mode", default=None, help="--plan: observation mode (default: the trainer's)")
    p.add_argument("--method", default="cvm", help="--plan: method (default cvm)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="--plan: a TrainConfig field")
    p.set_defaults(func=run)


def _plan(args: argparse.Namespace) -> int:
    from cvm_bench.agents.config import TrainConfig, check_kwargs
    from cvm_bench.commands.train import _parse_sets
    from cvm_bench.training import check_method
    from cvm_bench.training.memory import device_capacity, estimate

    d = {"task": args.plan, "method": args.method, **_parse_sets(args.set)}
    if args.num_envs is not None:
        if args.num_envs < 1:
            raise ValueError(f"--num-envs must be >= 1, got {args.num_envs}")
        d["num_envs"] = args.num_envs
    if args.obs_mode is not None:
        d["obs_mode"] = args.obs_mode
    cfg = TrainConfig.from_dict(d)
    check_method(cfg.method, cfg.regime)
    check_kwargs(cfg)
    if cfg.sim_backend != "torch":
        from cvm_bench.agents.envs import check_task

        check_task(cfg.task)
    est = estimate(cfg)
    where, cap = device_capacity(cfg.device)
    est["device"], est["device_bytes"] = where, cap
    warn = cap is not None and est["total"] > 0.9 * cap
    est["warning"] = (f"the estimate ({est['total'] / 2**30:.1f} GiB) exceeds 90% of {where}: lower --num-envs, "
                      f"num_steps or the mixture buffer's capacity (method_kwargs buffer_capacity)") if warn else None
    gib = 2**30
    print(f"memory plan: {cfg.task}, {cfg.method}, obs {cfg.obs_mode} {est['obs_shapes']}, N = {cfg.num_envs} envs x "
          f"T = {cfg.num_steps} steps ({est['per_transition']:,} bytes per stored transition)")
    for k, v in est["parts"].items():
        print(f"  {k:15s} {v / gib:9.3f} GiB")
    print(f"  {'total':15s} {est['total'] / gib:9.3f} GiB   (device: {where})")
    print("  an estimate: the simulator's own buffers and the framework's workspace come on top")
    if warn:
        print(f"WARNING: {est['warning']}")
    if args.json:
        from cvm_bench.commands import emit_json

        emit_json(args, est)
    return 0


def _child(code: str, timeout: float, all_lines: bool = False) -> tuple[bool, str | list[str]]:
    """Run ``code`` in a fresh interpreter; (ok, last line of stdout or the error). ``all_lines``: (ok, the
    stdout lines, then the error as the last line when it failed)."""
    env = dict(os.environ, MS_SKIP_ASSET_DOWNLOAD_PROMPT="1")
    try:
        out = subprocess.run(
            [sys.executable, "-c", textwrap.dedent(code)],
            capture_output=True, text=True, timeout=timeout, env=env,
        )
    except subprocess.TimeoutExpired as e:
        err = f"timed out after {timeout:.0f}s"
        printed = (e.stdout.decode(errors="replace") if isinstance(e.stdout, bytes) else e.stdout or "")
        return False, [*printed.strip().splitlines(), err] if all_lines else err
    lines = out.stdout.strip().splitlines()
    if out.returncode != 0:
        err = (out.stderr.strip().splitlines() or [f"exit code {out.returncode}"])[-1]
        return False, [*lines, err] if all_lines else err
    if all_lines:
        return True, lines or [""]
    return True, lines[-1] if lines else ""


def _torch_info() -> dict:
    try:
        import torch
    except Exception as e:  # noqa: BLE001
        return {"version": None, "error": str(e), "cuda": False, "devices": []}
    devices = ["cpu"]
    cuda = bool(torch.cuda.is_available())
    if cuda:
        devices += [f"cuda:{i} {torch.cuda.get_device_name(i)}" for i in range(torch.cuda.device_count())]
    return {"version": torch.__version__, "cuda": cuda, "devices": devices,
            "cuda_build": torch.version.cuda}


_DISTRIBUTIONS = {"mani_skill": "mani-skill", "sapien": "sapien", "open3d": "open3d", "ray": "ray", "mplib": "mplib"}


def _version(module: str) -> str | None:
    """The installed version of ``module``'s distribution (read from its metadata: nothing is imported)."""
    from importlib.metadata import PackageNotFoundError, version

    for dist in dict.fromkeys((_DISTRIBUTIONS.get(module, module), f"{module}-cpu")):  # open3d-cpu: the CPU wheel
        try:
            return version(dist)
        except PackageNotFoundError:
            continue
    return None


def _vulkaninfo_devices() -> list[dict]:
    """Run `vulkaninfo` (when installed) and parse its devices."""
    exe = shutil.which("vulkaninfo")
    if exe is None:
        return []
    try:
        out = subprocess.run([exe], capture_output=True, text=True, timeout=60).stdout
    except Exception:  # noqa: BLE001
        return []
    return parse_vulkaninfo(out)


def parse_vulkaninfo(out: str) -> list[dict]:
    """Devices in `vulkaninfo` output, each with the SAPIEN-required features it lacks."""
    # vulkaninfo prints one "GPU<n>:" block per physical device.
    devices = []
    for block in re.split(r"^GPU\d+:\s*$", out, flags=re.M)[1:]:
        m = re.search(r"deviceName\s*=\s*(.+)", block)
        if not m:
            continue
        missing = []
        for feat in SAPIEN_VK_FEATURES:
            fm = re.search(rf"\b{feat}\s*=\s*(\w+)", block)
            if fm is None or fm.group(1).lower() not in ("true", "1"):
                missing.append(feat)
        for ext in SAPIEN_VK_EXTENSIONS:
            if ext not in block:
                missing.append(ext)
        api = re.search(r"apiVersion\s*=\s*(\S+)", block)
        driver = re.search(r"driverInfo\s*=\s*(.+)", block)
        devices.append({
            "name": m.group(1).strip(),
            "api_version": api.group(1) if api else None,
            "driver": driver.group(1).strip() if driver else None,
            "missing_for_sapien": missing,
        })
    return devices


SAPIEN_PROBE = """
import json, sapien
s = sapien.render.get_device_summary()
devs = []
for block in s.split("GPU:")[1:]:
    lines = block.strip().splitlines()
    name = lines[0].strip()
    sup = any(l.strip().startswith("Supported:") and l.split(":")[1].strip() == "1" for l in lines)
    devs.append({"name": name, "supported": sup})
print(json.dumps(devs))
"""

CPU_PROBE = """
import json, gymnasium as gym, mani_skill.envs, torch
env = gym.make("PickCube-v1", obs_mode="state", sim_backend="cpu", render_backend="none")
env.reset(seed=0)
for _ in range(5):
    env.step(env.action_space.sample())
env.close()
print(json.dumps({"sim": True}), flush=True)  # the CPU sim works, whatever the render part does next
env = gym.make("PickCube-v1", obs_mode="rgb", sim_backend="cpu",
               sensor_configs=dict(width=64, height=64))
obs, _ = env.reset(seed=0)
obs, *_ = env.step(env.action_space.sample())
img = obs["sensor_data"]["base_camera"]["rgb"]
env.close()
print(json.dumps({"sim": True, "render": True, "std": float(img.float().std()), "shape": list(img.shape)}))
"""

GPU_SIM_PROBE = """
import json, gymnasium as gym, mani_skill.envs, torch
env = gym.make("PickCube-v1", obs_mode="state", num_envs=4, sim_backend="physx_cuda")
env.reset(seed=0)
env.step(env.action_space.sample())
env.close()
print(json.dumps({"ok": True}))
"""


def physx_gpu_library() -> dict:
    """Where SAPIEN keeps its PhysX GPU library (``~/.sapien/physx/<physx version>/libPhysXGpu_64.so``, downloaded
    from SAPIEN's release page on the first ``physx_cuda`` env), whether it is there, and the zip it comes from."""
    import platform

    try:
        import sapien.physx as physx

        version = physx.version()
    except Exception as e:  # noqa: BLE001  (no SAPIEN: nothing to find)
        return {"path": None, "present": False, "url": None, "error": f"SAPIEN's physx unavailable ({e})"}
    parent = Path.home() / ".sapien" / "physx" / version
    arch = "linux-aarch64-so" if platform.machine() in ("aarch64", "arm64") else "linux-so"
    lib = parent / "libPhysXGpu_64.so"
    return {"path": str(lib), "present": lib.is_file(), "error": None,
            "url": f"https://github.com/sapien-sim/physx-precompiled/releases/download/{version}/{arch}.zip"}


def physx_gpu_verdict(cuda: bool, run_probe) -> dict:
    """``physx_gpu``'s report: a real GPU env (``run_probe()`` -> (ok, output)) only when CUDA is visible AND SAPIEN's
    PhysX GPU library is on disk; missing, it is named with where it goes and how to stage it offline (creating the
    env would try to download it, and fail deep inside SAPIEN on a machine with no network)."""
    lib = physx_gpu_library()
    if not cuda:
        return {"ok": False, "error": "no CUDA device visible to torch", "library": lib}
    if not lib["present"]:
        where = lib["path"] or "~/.sapien/physx/<version>/libPhysXGpu_64.so"
        return {"ok": False, "library": lib,
                "error": (f"SAPIEN's PhysX GPU library is missing: {where}. SAPIEN downloads it on the first "
                          f"physx_cuda env from {lib['url'] or 'its release page'}; on a machine with no network, "
                          f"download that zip elsewhere and unzip it into {str(Path(where).parent)} (or copy the folder "
                          f"~/.sapien/physx/ from a machine that has it). The torch room-coverage simulator "
                          f"(sim_backend=\"torch\") needs none of it.")}
    ok, out = run_probe()
    return {"ok": ok, "error": None if ok else out, "library": lib}


def collect(timeout: float = 180.0) -> dict:
    """Run every probe; returns the report dict (``ok`` False when the CPU sim + render path fails)."""
    report: dict = {"python": sys.version.split()[0], "torch": _torch_info()}
    report["mani_skill"] = _version("mani_skill")
    report["sapien"] = _version("sapien")
    report["open3d"] = _version("open3d")
    report["ray"] = _version("ray")
    report["mplib"] = _version("mplib")

    vk = _vulkaninfo_devices()
    ok, out = _child(SAPIEN_PROBE, timeout) if report["sapien"] else (False, "sapien is not installed")
    sapien_devs = json.loads(out) if ok else []
    for d in sapien_devs:  # attach vulkaninfo's view of each device
        match = next((v for v in vk if v["name"].split(" (")[0] in d["name"] or d["name"] in v["name"]), None)
        if match:
            d.update({k: match[k] for k in ("api_version", "driver", "missing_for_sapien")})
    if not sapien_devs and vk:
        sapien_devs = [dict(v, supported=not v["missing_for_sapien"]) for v in vk]
    report["vulkan_devices"] = sapien_devs
    report["vulkan_error"] = None if ok else out
    report["render_device"] = next((d["name"] for d in sapien_devs if d.get("supported")), None)

    problems: list[str] = []
    if report["mani_skill"] is None:
        problems.append("mani-skill is not installed: run `make test` or `pip install -e .`")
    if report["render_device"] is None:
        missing = sorted({m for d in sapien_devs for m in d.get("missing_for_sapien", [])})
        why = f" (devices lack {', '.join(missing)})" if missing else ""
        problems.append(f"no Vulkan device that SAPIEN accepts{why}: {FIX_LAVAPIPE}")

    # one child for the CPU sim and then a camera on it (one ManiSkill import): its first line says the sim ran
    probe = _child(CPU_PROBE, timeout, all_lines=True) if report["mani_skill"] else (False, ["mani-skill missing"])
    lines = [json.loads(line) for line in probe[1] if line.startswith("{")]
    cpu_ok = bool(lines and lines[0].get("sim"))
    cpu_out = None if cpu_ok else probe[1][-1]
    report["physx_cpu"] = {"ok": cpu_ok, "error": cpu_out}
    if not cpu_ok:
        problems.append(f"PhysX CPU sim failed: {cpu_out}")
    render = lines[-1] if lines and lines[-1].get("render") else {}
    r_ok = bool(render)
    r_out = probe[1][-1] if not r_ok else None
    if not cpu_ok:
        r_out = "skipped: CPU sim failed"
    report["cpu_render"] = {"ok": r_ok and render.get("std", 0.0) > 0.0,
                            "image_std": render.get("std"), "error": None if r_ok else r_out}
    if not report["cpu_render"]["ok"]:
        problems.append(f"rendering a camera on the CPU sim failed ({r_out}): {FIX_LAVAPIPE}")

    report["physx_gpu"] = physx_gpu_verdict(report["torch"]["cuda"], lambda: _child(GPU_SIM_PROBE, timeout))

    report["coverage_kernels"] = _coverage_kernels()
    report["torch_sim"] = _torch_sim(report["torch"]["cuda"])
    if not report["torch_sim"]["ok"]:
        problems.append(f"the torch room-coverage simulator failed: {report['torch_sim']['error']}")
    report["problems"] = problems
    report["ok"] = not problems
    return report


def _coverage_kernels() -> dict:
    """Whether the coverage maps' C kernels build and load here (optional: numpy/torch code otherwise)."""
    import warnings

    from cvm_bench.coverage import native

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lib = native.load()
    why = str(caught[0].message) if caught else ("disabled by CVM_BENCH_NATIVE" if lib is None else None)
    return {"ok": lib is not None, "path": str(native.library_path()) if lib is not None else None, "error": why}


def _torch_sim(cuda: bool) -> dict:
    """Whether the torch simulator (``sim_backend="torch"``) builds and steps a batch here, on the CPU and, when
    torch sees one, on CUDA (in this process: it needs torch alone)."""
    import torch

    from cvm_bench.sim import TORCH_TASK_IDS, make_env

    out: dict = {"ok": True, "devices": [], "error": None}
    for device in ["cpu", *(["cuda"] if cuda else [])]:
        try:
            env = make_env(TORCH_TASK_IDS[0], num_envs=8, obs_mode="egocentric", device=device, layout_seed=0)
            env.reset(seed=0)
            env.action_space.seed(0)
            for _ in range(5):
                env.step(torch.as_tensor(env.action_space.sample(), device=device))
            env.close()
            out["devices"].append(device)
        except Exception as e:  # noqa: BLE001 (reported, never raised: doctor's job is to say what fails)
            out.update(ok=False, error=f"{device}: {type(e).__name__}: {e}")
            break
    return out


def _print_human(r: dict) -> None:
    t = r["torch"]
    print(f"python       {r['python']}")
    print(f"torch        {t['version']}  devices: {', '.join(t['devices'])}")
    print(f"mani-skill   {r['mani_skill'] or 'NOT INSTALLED'}")
    print(f"sapien       {r['sapien'] or 'NOT INSTALLED'}")
    print("vulkan devices:")
    if not r["vulkan_devices"]:
        print(f"  none found ({r['vulkan_error'] or 'no device'})")
    for d in r["vulkan_devices"]:
        verdict = "accepted by SAPIEN" if d.get("supported") else "REJECTED by SAPIEN"
        miss = d.get("missing_for_sapien") or []
        extra = f" (missing: {', '.join(miss)})" if miss and not d.get("supported") else ""
        print(f"  {d['name']}: {verdict}{extra}")
    yes = lambda ok: "works" if ok else "does not work"  # noqa: E731
    print(f"physx cpu    {yes(r['physx_cpu']['ok'])}" + (f"  ({r['physx_cpu']['error']})" if r["physx_cpu"]["error"] else ""))
    print(f"cpu render   {yes(r['cpu_render']['ok'])}")
    print(f"physx gpu    {yes(r['physx_gpu']['ok'])}" + (f"  ({r['physx_gpu']['error']})" if r["physx_gpu"]["error"] else ""))
    lib = r["physx_gpu"].get("library") or {}
    if lib.get("path"):
        print(f"  GPU library {'present' if lib['present'] else 'absent'}: {lib['path']}")
    print(f"open3d       {r['open3d'] or 'not installed (room coverage needs it: pip install open3d-cpu)'}")
    ts = r["torch_sim"]
    print("torch sim    " + (f"works on {', '.join(ts['devices'])} (sim_backend=\"torch\")" if ts["ok"]
                             else f"does not work ({ts['error']})"))
    k = r["coverage_kernels"]
    print("C kernels    " + ("built (room coverage's cell loops)" if k["ok"] else
                             f"not available, coverage runs its numpy/torch code, ~2-5x slower ({k['error']})"))
    print(f"ray          {r['ray'] or 'not installed (optional: pip install -e .[ray])'}")
    print(f"mplib        {r['mplib'] or 'not installed (optional: pip install -e .[mplib])'}")
    if r["problems"]:
        print("\nPROBLEMS:")
        for p in r["problems"]:
            print(f"  - {p}")
    else:
        print("\nall good: the CPU sim + render path works here")


def run(args: argparse.Namespace) -> int:
    if args.plan is not None:
        return _plan(args)
    report = collect(timeout=args.timeout)
    _print_human(report)
    if args.json:
        from cvm_bench.commands import emit_json

        emit_json(args, report)
    return 0 if report["ok"] else 1
