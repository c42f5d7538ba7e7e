"""Episode records of the room-coverage tasks: per-env trajectory buffers and the last finished episode.

:class:`EpisodeRecords` is a mixin of :class:`cvm_bench.tasks.room_coverage.RoomCoverageEnv`: it keeps
one (N, T, 4) trajectory buffer (x, y, yaw, floor per control step) on the env device, copies an
env's running episode into ``_last`` when the env is reset, and turns those into JSON-ready records
(the record contract is in docs/architecture.md). It reads the env's ``num_envs``, ``device``,
``_coverage``, ``_start``/``_goal`` and plan history.
"""

from __future__ import annotations

import torch

from cvm_bench.tasks import task_id_of

__all__ = ["EpisodeRecords"]


class EpisodeRecords:
    """Trajectory buffers and last-episode records (mixin; see the module docstring)."""

    TRAJECTORY_CAPACITY = 3001
    """Initial rows of the per-env trajectory buffers (the registered horizon + the start row); doubled as needed."""

    def _alloc_buffers(self) -> None:
        n, dev = self.num_envs, self.device
        cap = self.TRAJECTORY_CAPACITY
        if getattr(self, "_traj", None) is not None and self._traj.shape[0] == n:
            return
        self._max_traj_len = 0
        self._env_arange = torch.arange(n, device=dev)
        self._traj = torch.zeros(n, cap, 4, device=dev)
        self._traj_len = torch.zeros(n, dtype=torch.long, device=dev)
        self._start = torch.zeros(n, 3, device=dev)
        self._goal = torch.zeros(n, 3, device=dev)
        self._at_goal_steps = torch.zeros(n, dtype=torch.long, device=dev)
        self._success_once = torch.zeros(n, dtype=torch.bool, device=dev)
        self._last = dict(
            traj=torch.zeros(n, cap, 4, device=dev), len=torch.zeros(n, dtype=torch.long, device=dev),
            start=torch.zeros(n, 3, device=dev), goal=torch.zeros(n, 3, device=dev),
            coverage=torch.zeros(n, device=dev), area=torch.zeros(n, device=dev),
            success=torch.zeros(n, dtype=torch.bool, device=dev), version=torch.zeros(n, dtype=torch.long, device=dev),
            valid=torch.zeros(n, dtype=torch.bool, device=dev),
        )

    def _record_pose(self, pose: torch.Tensor, env_idx: torch.Tensor | None = None) -> None:
        if env_idx is None:
            self._traj[self._env_arange, self._traj_len.clamp(max=self._traj.shape[1] - 1)] = pose
            self._traj_len += 1
            return
        row = self._traj_len[env_idx].clamp(max=self._traj.shape[1] - 1)
        self._traj[env_idx, row] = pose[env_idx]
        self._traj_len[env_idx] = self._traj_len[env_idx] + 1

    def _bound_or_grow_trajectories(self) -> None:
        """The host-side bound ``_max_traj_len`` reached the buffer: after partial resets it overstates (it counts
        steps since the last full reset), so read the true longest trajectory first, a host read once per buffer
        length of steps, and grow only when an episode really is that long. An auto-reset batch's buffer then
        never outgrows its episodes' time limit."""
        self._max_traj_len = int(self._traj_len.max()) + 1
        if self._max_traj_len >= self._traj.shape[1]:
            self._grow_trajectories()

    def _grow_trajectories(self) -> None:
        """Double the trajectory buffers (an episode outgrew them; the env does not know its time limit)."""

        def grown(old: torch.Tensor) -> torch.Tensor:
            new = torch.zeros(old.shape[0], 2 * old.shape[1], old.shape[2], device=old.device)
            new[:, : old.shape[1]] = old
            return new

        self._traj = grown(self._traj)
        self._last["traj"] = grown(self._last["traj"])

    def _save_records(self, env_idx, mask: torch.Tensor | None = None) -> None:
        """Copy the running episode of envs ``env_idx`` (None: all) that took a step into the records;
        ``mask`` ((N,) bool on the env device, with ``env_idx`` None): only the envs where it is True, by
        masked writes (no host sync: the batched simulator's auto-reset)."""
        if getattr(self, "_traj", None) is None:
            return
        idx = torch.arange(self.num_envs, device=self.device) if env_idx is None else torch.as_tensor(
            env_idx, device=self.device).long()
        keep = self._traj_len[idx] > 1
        if mask is not None:
            keep = keep & mask
        dev = self.device
        cov = torch.as_tensor(self._coverage.fraction, dtype=torch.float32, device=dev)  # numpy or torch path
        area = torch.as_tensor(self._coverage.revealed_area_m2, dtype=torch.float32, device=dev)
        last = self._last

        def put(name, value):
            k = keep.view(-1, *([1] * (value.dim() - 1)))
            last[name][idx] = torch.where(k, value, last[name][idx])

        put("traj", self._traj[idx])
        put("len", self._traj_len[idx])
        put("start", self._start[idx])
        put("goal", self._goal[idx])
        put("coverage", cov[idx])
        put("area", area[idx])
        put("success", self._success_once[idx])
        put("version", torch.full_like(idx, self._plan_version))
        put("valid", torch.ones_like(keep))

    def _record_task_id(self) -> str:
        """The task id written into the records: the id ManiSkill's registry holds for this class."""
        return task_id_of(type(self))

    def last_episode_records(self, env_ids=None) -> list[dict | None]:
        """Per env (len N): the JSON-serialisable record of its last finished episode, or None. ``env_ids``: build
        only these envs' records (the others are None): a batch copies only their rows to the host.

        Keys: task, plan (FloorPlan.to_dict), trajectory ([[x, y, yaw, floor], ...], one row per
        control step, the start pose first), start / goal ([x, y, floor]), coverage,
        revealed_area_m2, success (reached the goal at some step), fov_deg, max_range, cell_size.
        A running episode is recorded when the env is next reset.
        """
        ids = list(range(self.num_envs)) if env_ids is None else [int(i) for i in env_ids]
        rows = torch.as_tensor(ids, dtype=torch.long)
        # the chosen envs' rows only, converted for logging (not a hot path)
        last = {k: v[rows.to(v.device)].cpu() for k, v in self._last.items()}
        task = self._record_task_id()
        out: list[dict | None] = [None] * self.num_envs
        for j, i in enumerate(ids):
            if not bool(last["valid"][j]):
                continue
            n = min(int(last["len"][j]), last["traj"].shape[1])
            plan = self._plan_history[int(last["version"][j])][i]
            traj = last["traj"][j, :n].tolist()
            out[i] = {
                "task": task, "plan": plan.to_dict(),
                "trajectory": [[r[0], r[1], r[2], int(r[3])] for r in traj],
                "start": [*last["start"][j, :2].tolist(), int(last["start"][j, 2])],
                "goal": [*last["goal"][j, :2].tolist(), int(last["goal"][j, 2])],
                "coverage": float(last["coverage"][j]), "revealed_area_m2": float(last["area"][j]),
                "success": bool(last["success"][j]), "fov_deg": self.fov_deg, "max_range": self.max_range,
                "cell_size": self.cell_size,
            }
        return out
