"""``cvm-bench solve``: run a task's scripted solver over seeded episodes and report its success rate.

    cvm-bench solve TASK --episodes N --seed S [--action-noise L] [--json] [--video DIR [--video-size PX]]
                    [--save-trajectories DIR]

Episode i uses seed S + i. ``--action-noise L`` executes the solver's actions with the offline datasets'
action noise (``cvm-bench collect --action-noise``; the same draws: episode i here is episode i of
``collect --seed S --action-noise L``), which is how the solvers' success under the offline suites'
noise is measured. ``--video`` writes one MP4 per episode (ManiSkill's RecordEpisode, the
env's human-render camera); ``--save-trajectories`` writes ManiSkill-format trajectory files
(``<task>_solver.h5`` + ``.json``: actions, env states, reset kwargs), an offline demo dataset that
ManiSkill's replay tools read. With ``--json`` the last line of stdout is one JSON object:
``{"task", "episodes", "seed", "action_noise", "success_rate", "successes", "seconds"}``, plus ``"coverage"`` (mean)
when the solver reports coverage. Task-agnostic: any task with a registered solver works.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("solve", help="run a task's scripted solver and print its success rate")
    p.add_argument("task", help="task id with a registered solver, e.g. CVM-Grasp-v1")
    p.add_argument("--episodes", type=int, default=20, help="number of episodes (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode i uses seed + i")
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="execute the actions with the datasets' action noise in [0, 1] (collect's --action-noise; "
                        "the same draws per episode); default 0")
    p.add_argument("--json", action="store_true", help="print one JSON object alone on stdout (the report goes to stderr)")
    p.add_argument("--video", metavar="DIR", help="write one MP4 per episode into DIR")
    p.add_argument(
        "--save-trajectories",
        metavar="DIR",
        help="write ManiSkill-format trajectories (.h5 + .json) into DIR",
    )
    p.add_argument("--video-size", type=int, default=512, help="video width = height in pixels (default 512)")
    p.set_defaults(func=run)


def _to_builtin(value):
    """Solver results may hold numpy / torch scalars: make them JSON-serialisable."""
    if hasattr(value, "item") and getattr(value, "ndim", 0) == 0:
        return value.item()
    if isinstance(value, dict):
        return {k: _to_builtin(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_builtin(v) for v in value]
    return value


def solve(
    task: str,
    episodes: int,
    seed: int = 0,
    video_dir: str | Path | None = None,
    trajectory_dir: str | Path | None = None,
    progress: bool = True,
    video_size: int = 512,
    action_noise: float = 0.0,
) -> dict:
    """Run the solver of ``task`` for ``episodes`` episodes (seeds seed..seed+episodes-1).

    Returns the summary dict printed by ``--json`` plus ``"results"`` (the solver's dict per episode).
    Raises ValueError for an unknown task / a task without a solver, or episodes < 1.
    """
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    import gymnasium as gym

    from cvm_bench.offline.datasets import NoisyActions, check_noise
    from cvm_bench.tasks import load_task_modules, task_ids
    from cvm_bench.tasks.solutions import get_solver

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"--episodes must be an int >= 1, got {episodes!r}")
    check_noise(action_noise, "--action-noise")
    load_task_modules()
    if task not in gym.registry:
        raise ValueError(f"unknown task {task!r}; cvm-bench tasks: {', '.join(task_ids())}")
    solve_episode, env_kwargs = get_solver(task)
    kwargs = dict(env_kwargs)
    kwargs.setdefault("obs_mode", "state")
    if video_dir is not None:
        if isinstance(video_size, bool) or not isinstance(video_size, int) or not 16 <= video_size <= 2048:
            raise ValueError(f"--video-size must be an int in [16, 2048], got {video_size!r}")
        kwargs["render_mode"] = "rgb_array"
        kwargs["human_render_camera_configs"] = dict(width=video_size, height=video_size)
    env = gym.make(task, **kwargs)
    if isinstance(env.unwrapped.single_action_space, gym.spaces.Dict):
        # multi-robot tasks: one flat action vector (RecordEpisode in mani-skill 3.0.1 needs one), in
        # the order of the Dict's keys; solvers accept both forms
        from mani_skill.utils.wrappers import FlattenActionSpaceWrapper

        env = FlattenActionSpaceWrapper(env)
    if trajectory_dir is not None or video_dir is not None:
        from mani_skill.utils.wrappers.record import RecordEpisode

        if trajectory_dir is not None:
            env = RecordEpisode(
                env,
                output_dir=str(trajectory_dir),
                save_trajectory=True,
                trajectory_name=f"{task}_solver",
                save_video=False,
                record_reward=True,
            )
        if video_dir is not None:
            env = RecordEpisode(
                env, output_dir=str(video_dir), save_trajectory=False, save_video=True, video_fps=20
            )
    if action_noise > 0:  # outermost: the recorded trajectories and videos hold the executed actions
        env = NoisyActions(env, action_noise, seed)
    results = []
    start = time.perf_counter()
    try:
        from tqdm import tqdm

        bar = tqdm(range(episodes), desc=task, unit="ep", file=sys.stderr, disable=not progress)
        from cvm_bench.process import check_interrupted

        for i in bar:
            check_interrupted()  # a Ctrl-C swallowed while the last episode's scene was torn down
            result = _to_builtin(solve_episode(env, seed + i))
            if "success" not in result:
                raise RuntimeError(f"the solver of {task} returned no 'success': {result}")
            result["seed"] = seed + i
            results.append(result)
            bar.set_postfix(success_rate=f"{sum(bool(r['success']) for r in results) / len(results):.2f}")
    finally:
        env.close()  # also flushes the last video / trajectory
    successes = [bool(r["success"]) for r in results]
    summary = {
        "task": task,
        "episodes": episodes,
        "seed": seed,
        "action_noise": float(action_noise),
        "success_rate": sum(successes) / episodes,
        "successes": successes,
        "seconds": round(time.perf_counter() - start, 3),
    }
    coverages = [float(r["coverage"]) for r in results if r.get("coverage") is not None]
    if coverages:
        summary["coverage"] = sum(coverages) / len(coverages)
    summary["results"] = results
    return summary


def run(args: argparse.Namespace) -> int:
    summary = solve(
        args.task,
        args.episodes,
        seed=args.seed,
        video_dir=args.video,
        trajectory_dir=args.save_trajectories,
        progress=not args.json,
        video_size=args.video_size,
        action_noise=args.action_noise,
    )
    results = summary.pop("results")
    for r in results:
        extra = "" if r.get("coverage") is None else f"  coverage {float(r['coverage']):.3f}"
        print(f"seed {r['seed']}: {'success' if r['success'] else 'FAIL'}{extra}")
    line = (
        f"{summary['task']}: success rate {summary['success_rate']:.2f} over {summary['episodes']} episodes"
    )
    if summary["action_noise"]:
        line += f" with action noise {summary['action_noise']:g}"
    if "coverage" in summary:
        line += f", mean coverage {summary['coverage']:.3f}"
    print(line + f" ({summary['seconds']:.1f} s)")
    if args.video:
        print(f"videos: {args.video}")
    if args.save_trajectories:
        print(f"trajectories: {Path(args.save_trajectories) / (args.task + '_solver.h5')}")
    if args.json:
        from cvm_bench.commands import emit_json

        emit_json(args, summary)
    return 0
