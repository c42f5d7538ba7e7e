"""Rollout observation memory: the trainer's compact store (``NextObs``) against a second (T, N) copy of s_{t+1}.

    python benchmarks/rollout_memory.py                     # the manipulation rgb layout, N = 64, T = 50
    python benchmarks/rollout_memory.py --num-envs 256 --steps 100 --done-rate 0.05

Side by side in one run, on the CPU: the bytes each layout allocates for T steps of N envs (the compact one: the
(T+1, N) sequence, room for T x N / 2 final observations, N spare rows and an int64 index; the dense one: obs and
next_obs, (T, N) each), the time of one rollout's writes into each, with episodes ending at ``--done-rate``
per step, and of one read of every s_{t+1} in encoder-sized chunks (the rgb key: gathered rows against views). Also the packed count's host reads per rollout (``NextObs.reads``). Prints one line per layout and the
ratios.
"""

from __future__ import annotations

import argparse
import time

import torch

from cvm_bench.agents.types import EnvSpec, RolloutBatch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--done-rate", type=float, default=0.02, help="chance that an env's episode ends at a step")
    p.add_argument("--image", type=int, default=128, help="rgb side (3 cameras, as the manipulation tasks' rgb)")
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args()
    T, N = a.steps, a.num_envs
    shapes = {"state": (50,), "rgb": (a.image, a.image, 9)}
    dtypes = {"state": torch.float32, "rgb": torch.uint8}
    spec = EnvSpec(obs_shapes=shapes, action_shape=(16,), num_actions=None, num_envs=N)
    g = torch.Generator().manual_seed(0)
    obs = {k: (torch.randint(0, 256, (N, *s), generator=g).to(dtypes[k]) if k == "rgb" else torch.randn(N, *s))
           for k, s in shapes.items()}
    dones = torch.rand(T, N, generator=g) < a.done_rate

    def row_bytes() -> int:
        return sum(v[0].numel() * v.element_size() for v in obs.values())

    # compact: what PPOTrainer allocates
    batch = RolloutBatch.allocate(T, spec, dtypes)
    compact = sum(v.numel() * v.element_size() for v in batch.obs.values()) + batch.next_obs.nbytes()
    times, reads = [], 0
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        batch.next_obs.begin()
        for t in range(T):
            batch.next_obs.write(t, obs, obs, dones[t])
        batch.next_obs.finish(obs)
        times.append(time.perf_counter() - t0)
        reads = batch.next_obs.reads
    t_compact = sorted(times)[len(times) // 2]
    # dense: obs and next_obs, (T, N) each, written per step
    dense_obs = {k: torch.zeros((T, N, *s), dtype=dtypes[k]) for k, s in shapes.items()}
    dense_next = {k: torch.zeros_like(v) for k, v in dense_obs.items()}
    dense = 2 * T * N * row_bytes()
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        for t in range(T):
            for k in obs:
                dense_obs[k][t] = obs[k]
                dense_next[k][t] = obs[k]
        times.append(time.perf_counter() - t0)
    t_dense = sorted(times)[len(times) // 2]
    # reading every s_{t+1} once, in encoder-sized chunks (what encode_chunked does): gathered rows / dense views
    from cvm_bench.agents.networks import ENCODE_CHUNK

    def read_compact():
        for c in batch.next_obs.chunks(ENCODE_CHUNK):
            c["rgb"].sum()

    def read_dense():
        flat = {k: v.reshape(T * N, *v.shape[2:]) for k, v in dense_next.items()}
        for i in range(0, T * N, ENCODE_CHUNK):
            flat["rgb"][i:i + ENCODE_CHUNK].sum()

    def median_time(f):
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
        return sorted(ts)[len(ts) // 2]

    r_compact, r_dense = median_time(read_compact), median_time(read_dense)
    gib = 1024 ** 3
    print(f"T = {T}, N = {N}, one observation {row_bytes():,} bytes, episodes ending at {a.done_rate:.0%} of steps")
    print(f"dense    obs + next_obs        {dense / gib:8.3f} GiB   writes {t_dense * 1e3:8.2f} ms, reads "
          f"{r_dense * 1e3:8.2f} ms per rollout")
    print(f"compact  sequence + finals     {compact / gib:8.3f} GiB   writes {t_compact * 1e3:8.2f} ms, reads "
          f"{r_compact * 1e3:8.2f} ms per rollout ({reads} host read(s) of the packed count)")
    print(f"ratio compact / dense: memory {compact / dense:.3f}, write time {t_compact / t_dense:.2f}, "
          f"read time {r_compact / r_dense:.2f}")


if __name__ == "__main__":
    main()
