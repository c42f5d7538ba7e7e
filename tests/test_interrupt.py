"""Ctrl-C is never lost: a SIGINT swallowed inside a destructor (as when SAPIEN tears a scene down between
episodes: Python prints "Exception ignored ..." and goes on) still stops the long loops and the verb exits 130."""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import time

import pytest

from cvm_bench import process

# the KeyboardInterrupt a destructor swallows is what these tests make happen
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


class _InterruptedInTeardown:
    def __del__(self):  # what the SIGINT that lands in a SAPIEN destructor amounts to
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler runs here, inside __del__: its KeyboardInterrupt is swallowed


def test_a_sigint_swallowed_in_a_destructor_is_still_seen(monkeypatch):
    old = signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(process, "_interrupted", False)
    try:
        process.install_sigint_handler()
        obj = _InterruptedInTeardown()
        del obj
        gc.collect()  # the KeyboardInterrupt raised in __del__ went nowhere
        assert process.interrupted()
        with pytest.raises(KeyboardInterrupt):
            process.check_interrupted()
    finally:
        signal.signal(signal.SIGINT, old)


def _doctor_exit(monkeypatch, fake_run) -> int:
    """``cvm-bench doctor``'s exit code with ``fake_run`` as the verb, no interrupt before it; the SIGINT handler
    that ``main`` installs is put back."""
    from cvm_bench.commands import doctor, main

    old = signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(process, "_interrupted", False)
    monkeypatch.setattr(doctor, "run", fake_run)
    try:
        return main(["doctor"])
    finally:
        signal.signal(signal.SIGINT, old)


def test_the_command_line_exits_130_when_the_interrupt_was_swallowed(monkeypatch, capsys):
    """A verb that returns normally after a swallowed Ctrl-C is not a success."""

    def fake_run(args):
        obj = _InterruptedInTeardown()
        del obj
        gc.collect()
        return 0

    assert _doctor_exit(monkeypatch, fake_run) == 130
    assert "interrupted" in capsys.readouterr().err


def test_an_error_after_an_interrupt_exits_130(monkeypatch, capsys):
    """A Ctrl-C that lands inside a binding's argument conversion comes back as another exception (pybind's
    TypeError): after the interrupt, the verb's failure is the interrupt's."""

    def fake_run(args):
        monkeypatch.setattr(process, "_interrupted", True)  # as the SIGINT handler does
        raise TypeError("incompatible function arguments")

    assert _doctor_exit(monkeypatch, fake_run) == 130
    assert "interrupted" in capsys.readouterr().err
    with pytest.raises(TypeError, match="a bug"):  # no interrupt: a bug stays a traceback
        _doctor_exit(monkeypatch, lambda args: (_ for _ in ()).throw(TypeError("a bug")))


@pytest.mark.slow  # a real collect subprocess and its SIGINT (CI: `make test-slow`)
def test_collect_stops_promptly_on_sigint_with_exit_130(tmp_path):
    env = {**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"}
    env.pop("CVM_BENCH_DEBUG", None)
    out = tmp_path / "ds"
    p = subprocess.Popen([sys.executable, "-m", "cvm_bench", "collect", "CVM-RoomCoverage-Easy-v1", "--episodes",
                          "500", "--env-kwargs", '{"max_episode_steps": 15, "layout_seed": 0}', "--out", str(out),
                          "--no-progress"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not any((out / "shards").glob("ep_000001.npz")) if (out / "shards").exists() else True:
        assert p.poll() is None and time.time() < deadline, p.stderr.read() if p.poll() is not None else "slow"
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    t0 = time.time()
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert time.time() - t0 < 30 and "interrupted" in err
    assert not (out / "card.json").exists()  # not finished, and resumable (its shards are kept)
