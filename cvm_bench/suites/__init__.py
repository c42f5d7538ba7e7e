"""The benchmark: suite files, the resumable runner, run records, tables, plots, report, throughput.

Modules: ``suite`` (TOML suites), ``runner`` (local process pool or Ray; each run's child process is
``worker``'s, its folder's lock ``lock``'s),
``results`` (run records, pooling over seeds), ``leaderboard`` (paper-style
tables), ``plots`` (learning curves, log-det growth, drift), ``report`` (one
static HTML page), ``throughput`` (steps/s vs plain PPO). The CLI verbs are in ``cvm_bench.commands``.
"""
