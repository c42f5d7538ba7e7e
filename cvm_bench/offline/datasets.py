"""Offline demonstration datasets: roll out a task's scripted solver, store ManiSkill trajectories.

``collect(task, ...)`` plays the solver of ``task`` (``cvm_bench.tasks.solutions``) for
``episodes`` seeded episodes and writes, in ``out_dir``::

    trajectories.h5     ManiSkill trajectory layout: traj_<i>/{obs/<key>, actions, rewards,
                        terminated, truncated, success, <metric key>...}, plus expert_actions
                        (the solver's own actions before the noise; see below); obs holds T+1 rows
                        (the reset observation first), the others T rows; one (T,) row per
                        info key of the task's declared metrics (``cvm_bench.metrics``)
    trajectories.json   {"env_info": {"env_id", "env_kwargs", "max_episode_steps"},
                        "episodes": [{"episode_id", "episode_seed", "reset_kwargs",
                        "control_mode", "elapsed_steps", "success", "metrics", ...}]}
                        (``metrics``: the episode's value of each declared metric, summed up
                        by the same ``EpisodeStats`` as the trainers' logs)
    card.json           the dataset card: task, solver, seeds, noise, success rate, size (MB),
                        ``metrics`` (each metric's mean over the episodes)
    shards/ep_<i>.npz   one file per finished episode: what makes collection resumable

Observation keys follow the trainers' ``VecEnv`` (``state`` float32, ``rgb``/``depth``
from ManiSkill's ``FlattenRGBDObservationWrapper``), so a policy trained on the dataset
runs unchanged in the evaluation envs. Discrete actions are stored as (T, 1) int64, so
ManiSkill's ``ManiSkillTrajectoryDataset`` (which ``vstack``s actions) reads them too.

Episode i is reset with seed ``seed + i``; action noise is drawn from a generator seeded
by (seed, i), so a resumed collection writes the same bytes as an uninterrupted one.
``actions`` are the executed (noisy) actions, what replays the trajectory; ``expert_actions`` the
solver's commands before the noise, the labels of DART-style imitation (Laskey et al., 2017:
collect with noise, learn the expert's correction): ``offline_kwargs.bc_labels = "expert"``.
Every file goes through :mod:`cvm_bench.io` (atomic writes).
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cvm_bench.io import atomic_write_bytes, atomic_write_json

FORMAT = "cvm-bench-offline-dataset"
VERSION = 1
H5_NAME, JSON_NAME, CARD_NAME = "trajectories.h5", "trajectories.json", "card.json"
OBS_MODES = ("state", "rgb", "depth", "rgbd")

def default_episodes(task: str) -> int:
    """The task class's ``DATASET_EPISODES``: the paper's count (Tables 6/7: teleoperated trajectories per
    navigation tier, expert demonstrations per manipulation task), 100 for a task without one."""
    from cvm_bench.tasks import task_fact

    return int(task_fact(task, "DATASET_EPISODES"))


def datasets_root() -> Path:
    """``$CVM_BENCH_CACHE/datasets`` (``~/.cache/cvm_bench/datasets`` when unset)."""
    from cvm_bench.io import cache_dir

    return cache_dir() / "datasets"


def default_dataset_dir(task: str, obs_mode: str = "state", action_noise: float = 0.0, seed: int = 0,
                        env_kwargs: dict | None = None, only_successes: bool = False) -> Path:
    """The cache location of a dataset: one folder per (task, obs mode, noise, seed, env kwargs, successes only,
    the task's scene and solver versions where they are past 1)."""
    name = f"{task}__{obs_mode}__noise{action_noise:g}__seed{seed}" + ("__successes" if only_successes else "")
    for what, version in (("scene", scene_version(task)), ("solver", solver_version(task))):
        if version != 1:  # an older scene's or solver's cached demos are not these: a new folder, collected again
            name += f"__{what}{version}"
    if env_kwargs:
        import hashlib

        name += "__" + hashlib.sha256(json.dumps(env_kwargs, sort_keys=True).encode()).hexdigest()[:8]
    return datasets_root() / name


def scene_version(task: str) -> int:
    """The task's ``SCENE_VERSION`` (1 for a task without one)."""
    from cvm_bench.tasks import task_fact

    return int(task_fact(task, "SCENE_VERSION"))


def solver_version(task: str) -> int:
    """The task's ``SOLVER_VERSION`` (1 for a task without one)."""
    from cvm_bench.tasks import task_fact

    return int(task_fact(task, "SOLVER_VERSION"))


def check_episodes(episodes: Any, name: str = "episodes") -> None:
    """ValueError naming ``name`` unless ``episodes`` is an int >= 1."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"{name} must be an int >= 1, got {episodes!r}")


def check_noise(noise: Any, name: str = "action_noise") -> None:
    """ValueError naming ``name`` unless ``noise`` is a number in [0, 1]."""
    if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not 0.0 <= noise <= 1.0:
        raise ValueError(f"{name} must be a number in [0, 1], got {noise!r}")


def check_obs_mode(obs_mode: Any, backend: str = "cpu") -> None:
    """ValueError naming ``obs_mode`` and the valid ones unless a dataset can be collected in it on ``backend``
    (the torch simulator adds its ``egocentric`` mode: the visual modes' vector part, no image)."""
    valid = OBS_MODES + (("egocentric",) if backend == "torch" else ())
    if obs_mode not in valid:
        raise ValueError(f"obs_mode={obs_mode!r}; valid values for a dataset on the {backend} backend: "
                         f"{', '.join(valid)}")


def _check_inputs(task: str, episodes: Any, obs_mode: str, action_noise: Any, seed: Any,
                  backend: str = "cpu") -> None:
    import gymnasium as gym

    import cvm_bench  # noqa: F401  (registers the task ids)
    from cvm_bench.tasks import TASK_IDS

    if task not in gym.registry:
        raise ValueError(f"unknown task {task!r}; cvm-bench tasks: {', '.join(TASK_IDS)}")
    from cvm_bench.tasks.solutions import get_solver

    get_solver(task)  # ValueError "no solver for task ..." listing the tasks that have one
    check_episodes(episodes)
    check_obs_mode(obs_mode, backend)
    check_noise(action_noise)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"dataset directory {str(out)!r} cannot be created: {e.strerror or e}") from None
    if not out.is_dir() or not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"dataset directory {str(out)!r} is not a writable directory")


def _np(x) -> np.ndarray:
    """A (1, ...) batched env value (torch or numpy) -> the env-0 row as numpy."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    return x[0] if x.ndim > 0 else x


def perturb_action(action, space, level: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The solver's ``action`` with the datasets' action noise of ``level`` in [0, 1] (see :class:`_Recorder`)
    drawn from ``rng``: (the executed action flat, as recorded; the same in the action's own shape)."""
    import gymnasium as gym

    if not isinstance(space, (gym.spaces.Box, gym.spaces.Discrete)):
        raise TypeError(f"action noise needs a Box or Discrete action space, got {space} (a Dict space: wrap the "
                        f"env in ManiSkill's FlattenActionSpaceWrapper first)")
    a = np.asarray(action.detach().cpu().numpy() if hasattr(action, "detach") else action)
    if isinstance(space, gym.spaces.Discrete):
        a = a.reshape(-1)[:1].astype(np.int64)
        if level > 0 and rng.random() < level:
            a = np.array([rng.integers(space.n)], dtype=np.int64)
        return a.copy(), a
    shape = a.shape
    flat = a.reshape(-1).astype(np.float32)
    if level > 0:
        low, high = space.low.reshape(-1), space.high.reshape(-1)
        half = np.where(np.isfinite(high - low), (high - low) / 2, 1.0)
        flat = np.clip(flat + rng.normal(0.0, 1.0, flat.shape) * level * half, low, high).astype(np.float32)
    return flat.copy(), flat.reshape(shape)


def noise_rng(seed: int, episode: int) -> np.random.Generator:
    """The action-noise generator of episode ``episode`` of a dataset (or ``solve`` run) seeded ``seed``."""
    return np.random.default_rng([seed, episode, 7919])


class NoisyActions:
    """gym.Wrapper-like proxy that executes a solver's actions with the datasets' action noise
    (:func:`perturb_action`), a fresh generator per reset (:func:`noise_rng`: episode k of
    ``cvm-bench solve --seed S --action-noise L`` is episode k of ``cvm-bench collect --seed S
    --action-noise L``); ``first_episode``: the index of the first reset's episode."""

    def __init__(self, env, level: float, seed: int, first_episode: int = 0):
        self.env, self.level, self.seed, self.episode = env, float(level), int(seed), int(first_episode) - 1
        self.space = getattr(env, "single_action_space", None) or env.unwrapped.single_action_space
        self.rng = noise_rng(self.seed, 0)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, *args, **kwargs):
        self.episode += 1
        self.rng = noise_rng(self.seed, self.episode)
        return self.env.reset(*args, **kwargs)

    def step(self, action):
        return self.env.step(perturb_action(action, self.space, self.level, self.rng)[1])


class _Recorder:
    """gym.Wrapper-like proxy that records what the solver does; optionally perturbs its actions.

    Noise (``level`` in [0, 1]): continuous actions get Gaussian noise of std ``level`` x half
    the Box range, clipped to the Box; a discrete action is replaced by a uniform one with
    probability ``level``. The executed (noisy) action is what is recorded, with every step's
    values of the task's declared metrics (``cvm_bench.metrics``), which an ``EpisodeStats``
    sums up as the trainers' logs and evaluator do.
    """

    def __init__(self, env, level: float, rng: np.random.Generator):

        from cvm_bench.metrics import declared_metrics

        self.env, self.level, self.rng = env, float(level), rng
        space = getattr(env, "single_action_space", None) or env.unwrapped.single_action_space
        self.space = space
        self.metrics = declared_metrics(type(env.unwrapped))
        # "success" always: ManiSkill's trajectory layout has it
        self.keys = tuple(dict.fromkeys(("success", *(m.info_key for m in self.metrics))))
        self.obs: list[dict] = []
        self.actions, self.rewards, self.term, self.trunc = [], [], [], []
        self.expert: list[np.ndarray] = []  # the solver's actions before the noise
        self.info: dict[str, list] = {}
        self.stats = None
        # ManiSkill's RecordEpisode layout: the env state at the reset and after every step (T + 1 rows), so
        # ManiSkill's replay tool can replay a demo by states (--use-env-states); ManiSkill envs only (the torch
        # simulator's state is not ManiSkill's scene state)
        self.record_states = hasattr(env.unwrapped, "get_state_dict") and getattr(env.unwrapped, "sim_backend",
                                                                                  None) != "torch"
        self.states: list[dict[str, np.ndarray]] = []

    def __getattr__(self, name):  # everything else (unwrapped, action_space, ...) is the env's
        return getattr(self.env, name)

    def _record_obs(self, obs) -> None:
        obs = obs if isinstance(obs, dict) else {"state": obs}
        self.obs.append({k: _np(v) for k, v in obs.items()})
        if self.record_states:
            self.states.append(_flat_state(self.env.unwrapped.get_state_dict()))

    def reset(self, *args, **kwargs):
        from cvm_bench.metrics import EpisodeStats

        obs, info = self.env.reset(*args, **kwargs)
        # what the solver reset with (the bimanual solvers reconfigure: a new object per seed), as RecordEpisode
        # records it, so ManiSkill's replay tool resets to the same scene
        self.reset_kwargs = {k: kwargs[k] for k in ("seed", "options") if kwargs.get(k) is not None}
        if isinstance(self.reset_kwargs.get("seed"), (int, np.integer)):
            self.reset_kwargs["seed"] = int(self.reset_kwargs["seed"])  # JSON (a numpy int is not)
        self.obs.clear()
        self.states.clear()
        for lst in (self.actions, self.rewards, self.term, self.trunc, self.expert):
            lst.clear()
        self.info = {}
        self.stats = EpisodeStats(self.metrics, 1)  # one env, on the CPU
        self._record_obs(obs)
        return obs, info

    def step(self, action):
        import torch

        recorded, a = perturb_action(action, self.space, self.level, self.rng)
        obs, reward, terminated, truncated, info = self.env.step(a)
        self.actions.append(recorded)
        self.expert.append(perturb_action(action, self.space, 0.0, self.rng)[0])  # level 0: no draw
        self.rewards.append(np.float32(_np(reward)))
        self.term.append(bool(_np(terminated)))
        self.trunc.append(bool(_np(truncated)))
        now = {k: _np(info[k]) for k in self.keys if k in info}
        self.info.setdefault("success", []).append(bool(now.get("success", False)))
        for k, v in now.items():
            if k != "success":
                self.info.setdefault(k, []).append(v)
        # the episode is the solver's whole run (it may step past a time limit): ended in episode()
        self.stats.update(torch.as_tensor(self.rewards[-1]).reshape(1),
                          {k: torch.as_tensor(v).reshape(1) for k, v in now.items()})
        self._record_obs(obs)
        return obs, reward, terminated, truncated, info

    def episode(self) -> tuple[dict[str, np.ndarray], dict[str, float | None]]:
        """The recorded episode as arrays: obs/<key> (T+1, ...), actions (T, A), rewards, flags and
        each metric key's values (T,) (bool flags, else float32); and the episode's metric values."""
        import torch

        out = {f"obs/{k}": np.stack([o[k] for o in self.obs]) for k in self.obs[0]}
        if self.states:
            out.update({f"env_states/{k}": np.stack([st[k] for st in self.states]).astype(np.float32)
                        for k in self.states[0]})
        out["actions"] = np.stack(self.actions)
        out["expert_actions"] = np.stack(self.expert)
        out["rewards"] = np.asarray(self.rewards, dtype=np.float32)
        out["terminated"] = np.asarray(self.term, dtype=bool)
        out["truncated"] = np.asarray(self.trunc, dtype=bool)
        for k, vals in self.info.items():
            arr = np.asarray(vals)
            out[k] = arr if arr.dtype == bool else arr.astype(np.float32)
        if "obs/state" in out:
            out["obs/state"] = out["obs/state"].astype(np.float32)
        ended = self.stats.end(torch.ones(1, dtype=torch.bool))
        values = {m.name: _finite(float(ended[m.name][0])) if m.name in ended else None for m in self.metrics}
        return out, values


def _flat_state(state: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """A nested ``get_state_dict()`` of one env -> {"actors/name": (D,), ...} (env 0's row of each tensor)."""
    out: dict[str, np.ndarray] = {}
    for k, v in state.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat_state(v, key + "/"))
        else:
            out[key] = _np(v)
    return out


def _finite(x: float) -> float | None:
    """A JSON-safe number: NaN and inf become None."""
    return x if np.isfinite(x) else None


def _legacy_metrics(arrays: dict[str, np.ndarray]) -> dict[str, float]:
    """A shard recorded before the metrics were data: its success (any step, last step) and coverage."""
    out = {"success_once": float(arrays["success"].any()), "success_at_end": float(arrays["success"][-1])}
    if "coverage" in arrays:
        out["coverage"] = float(arrays["coverage"][-1])
    return out


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def _write_npz(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, __meta__=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _read_npz(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """One episode shard; CorruptFileError naming it when it is damaged (delete it and re-run ``collect``:
    that episode alone is rolled out again)."""
    import zipfile

    from cvm_bench.errors import CorruptFileError

    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != "__meta__"}
            meta = json.loads(bytes(z["__meta__"]).decode())
    except (zipfile.BadZipFile, ValueError, KeyError, EOFError, UnicodeDecodeError, OSError) as e:
        if isinstance(e, OSError) and e.errno is not None:
            raise  # the filesystem's error (unreadable, vanished), not a damaged file
        raise CorruptFileError(path, f"damaged episode shard ({type(e).__name__}: {e}); delete it and re-run "
                                     f"collect to roll that episode out again") from None
    need = [k for k in ("actions", "rewards", "terminated", "truncated", "success") if k not in arrays]
    if need or not any(k.startswith("obs/") for k in arrays) or not isinstance(meta, dict) or "episode_seed" not in meta:
        raise CorruptFileError(path, f"incomplete episode shard (missing {need or 'obs/* or its metadata'}); "
                                     f"delete it and re-run collect to roll that episode out again")
    return arrays, meta


def _finished_shards(shards: Path) -> int:
    """Number of consecutive episode shards 0..k-1 present (the resume point)."""
    k = 0
    while (shards / f"ep_{k:06d}.npz").exists():
        k += 1
    return k


def collect(
    task: str,
    episodes: int | None = None,
    out_dir: str | Path | None = None,
    seed: int = 0,
    action_noise: float = 0.0,
    obs_mode: str = "state",
    env_kwargs: dict | None = None,
    progress: bool = True,
    episode_seeds: list[int] | None = None,
    only_successes: bool = False,
) -> dict:
    """Roll out the solver of ``task`` for ``episodes`` episodes into ``out_dir``; returns the card.

    episodes: default the paper's count (:func:`default_episodes`). out_dir: default
    :func:`default_dataset_dir`. Episode i uses seed ``seed + i``. ``env_kwargs`` are added to
    the solver's own ``gym.make`` kwargs (e.g. ``max_episode_steps``, ``camera_size``).
    ``episode_seeds``: explicit reset seeds, one per episode, instead of ``seed + i`` (e.g. demos of
    exactly the episodes an evaluation plays). ``only_successes``: keep only the demos in which the solver
    succeeded, trying seeds ``seed``, ``seed + 1``, ... until ``episodes`` are kept (at most
    ``MAX_TRIES_PER_DEMO`` x ``episodes`` tries: ValueError naming the count when too few succeed); the card
    reports ``tried`` and ``kept`` (and the failed seeds).
    Re-running with the same arguments continues after the episodes already written (and
    returns at once when the dataset is complete); other arguments over an existing dataset
    raise ValueError. Bad input raises ValueError naming the bad value: unknown task, a task
    without a solver, episodes < 1, an unwritable directory.
    """
    if episode_seeds is not None:
        episode_seeds = [int(x) for x in episode_seeds]
        episodes = len(episode_seeds) if episodes is None else episodes
        if episodes != len(episode_seeds):
            raise ValueError(f"episodes={episodes} but {len(episode_seeds)} episode_seeds given")
    episodes = default_episodes(task) if episodes is None else episodes
    _check_inputs(task, episodes, obs_mode, action_noise, seed, (env_kwargs or {}).get("sim_backend", "cpu"))
    if not isinstance(only_successes, bool):
        raise ValueError(f"only_successes must be true or false, got {only_successes!r}")
    if only_successes and episode_seeds is not None:
        raise ValueError("only_successes tries seeds seed, seed + 1, ... itself; it does not take episode_seeds")
    extra = dict(env_kwargs or {})
    from cvm_bench.agents.config import check_env_kwargs

    # as train checks them (the key, the valid ones), before anything is written
    check_env_kwargs(task, extra.get("sim_backend", "cpu"), {k: v for k, v in extra.items() if k != "sim_backend"},
                     "collect env_kwargs")
    out = Path(out_dir) if out_dir is not None else default_dataset_dir(task, obs_mode, action_noise, seed, extra,
                                                                        bool(only_successes))
    _check_writable(out)
    from cvm_bench.tasks.solutions import get_solver

    solve_episode, solver_kwargs = get_solver(task)
    backend = extra.pop("sim_backend", "cpu")  # the ManiSkill CPU sim, or the torch simulator (room coverage)
    make_kwargs = {**solver_kwargs, **extra, "obs_mode": obs_mode, "sim_backend": backend}
    if backend == "torch":  # one env on the CPU; the solver resets it itself, as the ManiSkill env
        make_kwargs = {"device": "cpu", **make_kwargs, "auto_reset": False}
    params = {"format": FORMAT, "version": VERSION, "task": task, "seed": seed, "action_noise": float(action_noise),
              "obs_mode": obs_mode, "env_kwargs": make_kwargs, "episode_seeds": episode_seeds, "solver": f"{solve_episode.__module__}.{solve_episode.__name__}",
              "scene_version": scene_version(task), "solver_version": solver_version(task)}
    if only_successes:  # (absent otherwise: datasets collected before the option keep their manifests)
        params["only_successes"] = True
    with _one_collector(out):
        return _collect_into(out, params, episodes, solve_episode, progress)


@contextlib.contextmanager
def _one_collector(out: Path):
    """Hold the directory's lock: runs of a suite that start together on one uncollected "auto"
    dataset wait here for the first, then find it complete."""
    with open(out / ".collect.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _collect_into(out: Path, params: dict, episodes: int, solve_episode, progress: bool) -> dict:
    """The rest of :func:`collect`, under the lock: check/write the manifest, roll out the missing
    episodes, assemble."""
    task, seed, action_noise = params["task"], params["seed"], params["action_noise"]
    episode_seeds, obs_mode, make_kwargs = params["episode_seeds"], params["obs_mode"], params["env_kwargs"]
    manifest = out / "collect.json"
    if manifest.exists():
        from cvm_bench.errors import read_json

        old = read_json(manifest, "the collection's settings (an object); delete it to start the dataset over")
        old.setdefault("scene_version", 1)  # collected before scenes / solvers had versions: the first
        old.setdefault("solver_version", 1)
        diff = sorted(k for k in params if old.get(k) != params[k])
        if diff:
            raise ValueError(f"{out} holds a dataset collected with other settings ({', '.join(diff)} differ); "
                             f"choose another --out or the same settings")
    else:
        atomic_write_json(manifest, params)
    shards = out / "shards"
    shards.mkdir(exist_ok=True)
    done = min(_finished_shards(shards), episodes)
    if done < episodes:
        if params.get("only_successes"):
            _roll_out_successes(task, solve_episode, make_kwargs, out, done, episodes, seed, action_noise, obs_mode,
                                progress)
        else:
            seeds = episode_seeds or [seed + i for i in range(episodes)]
            _roll_out(task, solve_episode, make_kwargs, shards, range(done, episodes), seeds, seed, action_noise,
                      obs_mode, progress)
    card_path = out / CARD_NAME
    if card_path.exists():
        try:
            card = json.loads(card_path.read_text())
        except ValueError:  # damaged: the shards are the truth, the files are assembled again below
            card = None
        if isinstance(card, dict) and card.get("episodes") == episodes and (out / H5_NAME).exists():
            return card
    return _assemble(out, params, episodes)


def _roll_out(task, solve_episode, make_kwargs, shards: Path, ids: range, seeds: list[int], seed: int,
              noise: float, obs_mode: str, progress: bool) -> None:
    from tqdm import tqdm

    env = _make_env(task, make_kwargs, obs_mode)
    try:
        bar = tqdm(ids, total=ids.stop, initial=ids.start, desc=f"collect {task}", unit="ep", file=sys.stderr,
                   disable=not progress, dynamic_ncols=True)
        from cvm_bench.process import check_interrupted

        for i in bar:
            check_interrupted()  # a Ctrl-C swallowed while the last episode's scene was torn down
            arrays, meta = _one_demo(env, solve_episode, seeds[i], noise_rng(seed, i), noise)
            _write_npz(shards / f"ep_{i:06d}.npz", arrays, {"episode_id": i, **meta})
    finally:
        env.close()


def _make_env(task, make_kwargs, obs_mode):
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    import gymnasium as gym

    from cvm_bench.agents.env_worker import (
        wrap_maniskill,  # the trainers' wrapping: their VecEnv's keys and layout
    )
    return wrap_maniskill(gym.make(task, num_envs=1, **make_kwargs), obs_mode)


def _one_demo(env, solve_episode, episode_seed: int, rng: np.random.Generator, noise: float):
    rec = _Recorder(env, noise, rng)
    result = solve_episode(rec, episode_seed)
    arrays, values = rec.episode()
    return arrays, {"episode_seed": episode_seed, "reset_kwargs": getattr(rec, "reset_kwargs", {"seed": episode_seed}),
                    "action_space": _space_info(rec.space),
                    "solver_result": {k: (v.item() if hasattr(v, "item") else v) for k, v in result.items()},
                    "metrics": values}


MAX_TRIES_PER_DEMO = 10
TRIES_NAME = "tries.json"  # only_successes: how many seeds were tried, which failed (resumable)


def _roll_out_successes(task, solve_episode, make_kwargs, out: Path, done: int, episodes: int, seed: int,
                        noise: float, obs_mode: str, progress: bool) -> None:
    """Try seeds seed + k, k = 0, 1, ..., keeping successful demos as shards 0..episodes-1; the tries so far are in
    ``tries.json`` (written after every try) and in each kept shard's ``try_index``, so a resumed collection
    continues with the next untried seed and writes the same bytes."""
    from tqdm import tqdm

    from cvm_bench.io import atomic_write_json
    from cvm_bench.process import check_interrupted

    shards = out / "shards"
    tries_path = out / TRIES_NAME
    state = {"tried": 0, "failed": []}
    if tries_path.exists():
        from cvm_bench.errors import read_json

        state = read_json(tries_path, "the tried seeds of an only-successes collection (an object)")
    if done:  # the last kept shard's try is the floor (a kill between the shard and tries.json)
        _, meta = _read_npz(shards / f"ep_{done - 1:06d}.npz")
        state["tried"] = max(int(state.get("tried", 0)), int(meta.get("try_index", -1)) + 1)
    k, failed = int(state.get("tried", 0)), list(state.get("failed", []))
    limit = MAX_TRIES_PER_DEMO * episodes
    env = _make_env(task, make_kwargs, obs_mode)
    try:
        bar = tqdm(total=episodes, initial=done, desc=f"collect {task} (successes)", unit="ep", file=sys.stderr,
                   disable=not progress, dynamic_ncols=True)
        while done < episodes:
            check_interrupted()
            if k >= limit:
                raise ValueError(f"only_successes: {done} successful demos of {task} in {k} tries ({len(failed)} "
                                 f"failed); {episodes} were asked for (at most {MAX_TRIES_PER_DEMO} tries per demo): "
                                 f"lower the action noise or the episode count")
            arrays, meta = _one_demo(env, solve_episode, seed + k, noise_rng(seed, k), noise)
            if bool(arrays["success"].any()):
                _write_npz(shards / f"ep_{done:06d}.npz", arrays, {"episode_id": done, "try_index": k, **meta})
                done += 1
                bar.update(1)
            else:
                failed.append(seed + k)
            k += 1
            atomic_write_json(tries_path, {"tried": k, "failed": failed})
    finally:
        env.close()


def _space_info(space) -> dict:
    """What a learner needs of the action space: ``num_actions`` (Discrete) or Box ``low``/``high``."""
    if hasattr(space, "n"):
        return {"num_actions": int(space.n)}
    return {"low": np.asarray(space.low, dtype=np.float64).reshape(-1).tolist(),
            "high": np.asarray(space.high, dtype=np.float64).reshape(-1).tolist()}


def _assemble(out: Path, params: dict, episodes: int) -> dict:
    """Merge shards 0..episodes-1 into trajectories.h5/.json and write the card."""
    import h5py

    entries, successes, steps, coverages = [], [], 0, []
    metric_values: dict[str, list[float | None]] = {}
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        for i in range(episodes):
            arrays, meta = _read_npz(out / "shards" / f"ep_{i:06d}.npz")
            action_space = meta["action_space"]
            g = f.create_group(f"traj_{i}")
            for k, v in arrays.items():
                if k in ("actions", "expert_actions") and v.ndim == 1:
                    v = v[:, None]
                g.create_dataset(k, data=v, compression="gzip" if v.dtype == np.uint8 else None)
            T = int(arrays["actions"].shape[0])
            steps += T
            ok = bool(arrays["success"].any())
            successes.append(ok)
            entry = {"episode_id": i, "episode_seed": meta["episode_seed"],
                     "reset_kwargs": meta.get("reset_kwargs", {"seed": meta["episode_seed"]}),
                     "control_mode": params["env_kwargs"].get("control_mode"), "elapsed_steps": T,
                     "success": ok, "info": {"solver": meta["solver_result"]}}
            if "coverage" in arrays:
                entry["coverage"] = float(arrays["coverage"][-1])
                coverages.append(entry["coverage"])
            # the episode's declared metrics (a shard written before them: its success and coverage)
            entry["metrics"] = meta["metrics"] if "metrics" in meta else _legacy_metrics(arrays)
            for name, v in entry["metrics"].items():
                metric_values.setdefault(name, []).append(v)
            entries.append(entry)
    from cvm_bench.agents.envs import max_episode_steps_of

    env_info = {"env_id": params["task"], "env_kwargs": params["env_kwargs"],
                "max_episode_steps": max_episode_steps_of(params["task"], params["env_kwargs"])}
    atomic_write_bytes(out / H5_NAME, buf.getvalue())
    atomic_write_json(out / JSON_NAME, {"env_info": env_info, "episodes": entries,
                                        "source": {k: params[k] for k in ("format", "version", "solver")}})
    size = sum((out / n).stat().st_size for n in (H5_NAME, JSON_NAME)) / 2**20
    card = {
        "format": FORMAT, "version": VERSION, "task": params["task"], "solver": params["solver"],
        "episodes": episodes, "seeds": params["episode_seeds"] or [params["seed"], params["seed"] + episodes - 1],
        "action_noise": params["action_noise"], "obs_mode": params["obs_mode"], "env_kwargs": params["env_kwargs"],
        "action_space": action_space, "num_actions": action_space.get("num_actions"), "transitions": steps, "success_rate": sum(successes) / episodes,
        "coverage": (sum(coverages) / len(coverages)) if coverages else None, "size_mb": round(size, 3),
        # per declared metric, the mean over the episodes that have a value (None: none has)
        "metrics": {name: _mean([v for v in vals if v is not None]) for name, vals in metric_values.items()},
        "only_successes": bool(params.get("only_successes", False)), "kept": episodes, "tried": episodes,
        "scene_version": params["scene_version"], "solver_version": params["solver_version"],
    }
    if params.get("only_successes"):
        tries = json.loads((out / TRIES_NAME).read_text()) if (out / TRIES_NAME).exists() else {}
        card["tried"] = int(tries.get("tried", episodes))
        card["failed_seeds"] = list(tries.get("failed", []))
        card["seeds"] = [e["episode_seed"] for e in entries]
    atomic_write_json(out / CARD_NAME, card)
    return card
