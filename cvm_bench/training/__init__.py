"""The run loop above both trainers: ``train(cfg, out_dir)`` for PPO (online) and SAC+BC (offline).

Modules: ``trainer`` (the ``Trainer`` protocol both implement, ``make_trainer``, ``check_method``),
``checkpoints`` (the checkpoint files and the one configuration check of a resume), ``rundir``
(the loop: config.json, metrics.jsonl, TensorBoard, evaluation, checkpoints, final.json).
The suites and the CLI call ``train``; nothing below this package imports it.
"""

from cvm_bench.training.checkpoints import check_config, checkpoint_paths, load_checkpoint, save_checkpoint
from cvm_bench.training.rundir import final_record, run_metadata, train
from cvm_bench.training.trainer import Trainer, check_method, check_regime_inputs, make_trainer

__all__ = ["Trainer", "check_config", "check_method", "checkpoint_paths", "final_record", "load_checkpoint",
           "check_regime_inputs", "make_trainer", "run_metadata", "save_checkpoint", "train"]
