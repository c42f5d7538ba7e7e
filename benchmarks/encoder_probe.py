"""Does an offline image learner's encoder see the object? A probe of its features against the pepper's pose.

    python benchmarks/encoder_probe.py RUN_DIR [RUN_DIR ...]      # each run's newest checkpoint
    python benchmarks/encoder_probe.py RUN_DIR --checkpoint 1 --json

For each run (an offline run on a manipulation image dataset), the image encoder of its checkpoint
(``encoder.image``: the conv stack and its projection, what the actor and critics read) embeds the first
``--frames`` frames of every demo (before the hand reaches the pepper, so the pepper has not moved), frozen; a
two-layer MLP is fitted on the demos of the first (1 - ``--holdout``) part of the dataset to the pepper's xy and
yaw (as sin / cos of twice the yaw: a top grasp is the same under half a turn) read from the demos' recorded env
states, and scored on the held-out demos: the mean xy error (cm) and yaw error (degrees). The same probe of a
freshly initialised encoder of the same architecture is the floor to compare against (``random`` in the output);
an end-to-end supervised encoder reaches about 0.7 cm and 4 degrees on CVM-Grasp-v1's 64x64 close view.

The pose is read only here, for the diagnosis: no learner sees it. Seeded (torch generator 0): the same run gives
the same figures.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np
import torch

from cvm_bench.agents.networks import IMAGE_KEYS, ImageEncoder
from cvm_bench.agents.types import EnvSpec
from cvm_bench.offline.datasets import H5_NAME
from cvm_bench.offline.sac import SACConfig
from cvm_bench.training.checkpoints import checkpoint_paths, load_checkpoint

PREFIX = "encoder.image."


def _frames(dataset: Path, frames: int) -> tuple[dict[str, torch.Tensor], np.ndarray, np.ndarray]:
    """(images per key (M, H, W, C) uint8, targets (M, 4): x, y, sin 2yaw, cos 2yaw, demo index (M,))."""
    with h5py.File(dataset / H5_NAME, "r") as f:
        names = sorted((k for k in f if k.startswith("traj_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise SystemExit(f"{dataset}: no traj_* groups in {H5_NAME}")
        keys = [k for k in IMAGE_KEYS if f"obs/{k}" in f[names[0]]]
        if not keys or "env_states/actors/pepper" not in f[names[0]]:
            raise SystemExit(f"{dataset}: needs image observations ({', '.join(IMAGE_KEYS)}) and the pepper's env "
                             f"states; has {list(f[names[0]]['obs'])}")
        imgs: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        targets, demo = [], []
        for i, name in enumerate(names):
            g = f[name]
            n = min(frames, g[f"obs/{keys[0]}"].shape[0])
            for k in keys:
                imgs[k].append(g[f"obs/{k}"][:n])
            pose = g["env_states/actors/pepper"][:n]  # p (3), q (wxyz, 4), velocities
            yaw = 2 * np.arctan2(pose[:, 6], pose[:, 3])  # the pepper lies flat: a rotation about z
            targets.append(np.stack([pose[:, 0], pose[:, 1], np.sin(2 * yaw), np.cos(2 * yaw)], 1))
            demo += [i] * n
    return ({k: torch.from_numpy(np.concatenate(v)) for k, v in imgs.items()},
            np.concatenate(targets).astype(np.float32), np.asarray(demo))


def _encoder(arch: str, images: dict[str, torch.Tensor], state: dict | None) -> ImageEncoder:
    shapes = {k: tuple(v.shape[1:]) for k, v in images.items()}
    out_dim = 256 if state is None else state[PREFIX + "proj.0.weight"].shape[0]
    enc = ImageEncoder(EnvSpec(obs_shapes=shapes, action_shape=(1,), num_actions=None, num_envs=1), out_dim, arch)
    if state is not None:
        enc.load_state_dict({k[len(PREFIX):]: v for k, v in state.items() if k.startswith(PREFIX)})
    return enc.eval()


def _probe(feats: torch.Tensor, y: np.ndarray, train: np.ndarray, updates: int) -> dict[str, float]:
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    mu, sd = feats[train].mean(0), feats[train].std(0).clamp_min(1e-6)
    x = (feats - mu) / sd
    yt = torch.from_numpy(y)
    xy_mu, xy_sd = yt[train, :2].mean(0), yt[train, :2].std(0)
    target = torch.cat([(yt[:, :2] - xy_mu) / xy_sd, yt[:, 2:]], 1)
    mlp = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, 4))
    opt = torch.optim.Adam(mlp.parameters(), 1e-3, weight_decay=1e-4)
    rows = torch.from_numpy(np.flatnonzero(train))
    for _ in range(updates):
        i = rows[torch.randint(0, len(rows), (256,), generator=g)]
        loss = (mlp(x[i]) - target[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    test = torch.from_numpy(~train)
    with torch.no_grad():
        p = mlp(x[test])
    xy = p[:, :2] * xy_sd + xy_mu
    err_xy = (xy - yt[test, :2]).norm(dim=1).mean().item() * 100
    d = torch.atan2(p[:, 2], p[:, 3]) - torch.atan2(yt[test, 2], yt[test, 3])
    d = torch.remainder(d + np.pi, 2 * np.pi) - np.pi  # twice the yaw error, wrapped
    return {"xy_cm": round(err_xy, 2), "yaw_deg": round(float(d.abs().mean() / 2 * 180 / np.pi), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="offline run directories on one image dataset")
    ap.add_argument("--checkpoint", type=int, default=-1, help="which checkpoint of each run (index; -1: newest)")
    ap.add_argument("--frames", type=int, default=15, help="first frames of each demo (the pepper at rest)")
    ap.add_argument("--holdout", type=float, default=0.2, help="the last fraction of demos, held out")
    ap.add_argument("--updates", type=int, default=1500, help="probe MLP updates")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not 0 < args.holdout < 1 or args.frames < 1 or args.updates < 1:
        raise SystemExit(f"need 0 < --holdout < 1, --frames >= 1, --updates >= 1; got {args.holdout}, {args.frames}, "
                         f"{args.updates}")
    torch.set_num_threads(1)
    configs = []
    for r in args.runs:
        if not (r / "config.json").is_file():
            raise SystemExit(f"{r}: not a run directory (no config.json)")
        configs.append(json.loads((r / "config.json").read_text()))
    datasets = {str(c.get("dataset")) for c in configs}
    if len(datasets) != 1:
        raise SystemExit(f"the runs must share one dataset, got {sorted(datasets)}")
    dataset = Path(datasets.pop())
    if not (dataset / H5_NAME).is_file():
        raise SystemExit(f"the runs' dataset {str(dataset)!r} has no {H5_NAME} (an offline run's dataset folder)")
    images, y, demo = _frames(dataset, args.frames)
    train = demo < np.quantile(np.unique(demo), 1 - args.holdout)
    rows = {}
    archs = [(c.get("offline_kwargs") or {}).get("image_encoder", SACConfig.image_encoder) for c in configs]
    for arch in sorted(set(archs)):
        torch.manual_seed(0)
        with torch.no_grad():
            feats = _encoder(arch, images, None)(images)
        rows[f"random ({arch})"] = _probe(feats, y, train, args.updates)
    for run, cfg, arch in zip(args.runs, configs, archs):
        paths = checkpoint_paths(run)
        if not -len(paths) <= args.checkpoint < len(paths):
            raise SystemExit(f"{run}: no checkpoint {args.checkpoint}; it has {len(paths)}")
        state = load_checkpoint(paths[args.checkpoint])["learner"]
        if PREFIX + "proj.0.weight" not in state:
            raise SystemExit(f"{run}: its learner has no image encoder (trained on {cfg.get('obs_mode')!r})")
        with torch.no_grad():
            feats = _encoder(arch, images, state)(images)
        rows[f"{run.name} ({paths[args.checkpoint].stem})"] = _probe(feats, y, train, args.updates)
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{len(np.unique(demo))} demos x up to {args.frames} frames, {int((~train).sum())} held-out frames")
    for name, r in rows.items():
        print(f"  {name:40s} xy {r['xy_cm']:6.2f} cm   yaw {r['yaw_deg']:5.1f} deg")


if __name__ == "__main__":
    main()
