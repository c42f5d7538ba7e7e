"""The shape of the offline bonus over a dataset: what the learner's reward is made of.

    python benchmarks/offline_bonus_shape.py                      # offline-quick's dataset and CVM
    python benchmarks/offline_bonus_shape.py --method rnd --json

Builds the offline trainer of the ``offline-quick`` suite (CVM-Grasp-v1, 200 solver demos with 1%
action noise, collected into the cache on first use) for ``--method``, runs its first iteration's
bonus, and prints, over the dataset's transitions: the scaled bonus ``int_coef * b / scale`` that is
added to the task reward (its mean, std, and its mean per step of the demos, in bins of 5 steps),
the task reward's mean per step, and the Spearman correlation of the scaled bonus with the step
index (a bonus that only falls with time acts as a living reward). With ``--json`` the last line is
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", default="cvm")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    import torch
    from scipy.stats import spearmanr

    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.offline.train import OfflineTrainer
    from cvm_bench.suites.suite import load_suite

    torch.set_num_threads(1)
    suite = load_suite("offline-quick")
    run = next(r for r in suite.runs() if r.config["method"] == args.method and r.config["seed"] == 0)
    tr = OfflineTrainer(TrainConfig.from_dict(run.config))
    tr.iterate()  # the first iteration: the bonus as the learner sees it
    d = tr.data
    reward = tr._rewards.cpu().numpy()
    task = (tr.cfg.effective_ext_coef * tr.cfg.reward_scale * d.rewards).cpu().numpy()
    added = reward - task
    step = (torch.arange(d.num_transitions) - torch.repeat_interleave(d.starts.cpu(), d.lengths.cpu())).numpy()
    bins = {}
    for lo in range(0, int(step.max()) + 1, 5):
        m = (step >= lo) & (step < lo + 5)
        bins[f"{lo}-{lo + 4}"] = round(float(added[m].mean()), 4)
    out = {"method": args.method, "transitions": int(d.num_transitions), "trajectories": int(d.num_trajectories),
           "added_mean": float(added.mean()), "added_std": float(added.std()),
           "task_reward_mean": float(task.mean()), "spearman_added_vs_step": float(spearmanr(added, step)[0]),
           "added_mean_by_step": bins}
    for k, v in out.items():
        print(f"{k:24s} {v}")
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
