"""The command line: one module per verb, a fast --help, every bad input and OSError a one-line error."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from cvm_bench import commands
from cvm_bench.commands import main

VERBS = ("doctor", "solve", "train", "run", "leaderboard", "report", "coverage-map", "throughput")


def test_every_verb_is_one_explicit_module():
    parser = commands.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert tuple(sub.choices) == VERBS
    for module in commands.COMMANDS:
        assert callable(module.add_parser) and callable(module.run)


def test_help_imports_no_simulator_or_torch():
    probe = ("import sys, json\nfrom cvm_bench.commands import build_parser\nbuild_parser()\n"
             "print(json.dumps([m for m in ('torch', 'sapien', 'mani_skill') if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
    out = subprocess.run([sys.executable, "-m", "cvm_bench", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and all(v in out.stdout for v in VERBS)
