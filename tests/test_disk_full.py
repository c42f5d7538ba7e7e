"""A full disk while a checkpoint is written: the OSError it is (ENOSPC, naming the file), one line on the command
line, never torch's RuntimeError; the run resumes afterwards from the last intact checkpoint."""

from __future__ import annotations

import errno

import pytest
import torch

from cvm_bench import io


class _FullDisk:
    """A file whose disk fills after ``room`` bytes (what a real full disk does to write())."""

    def __init__(self, real, room: int):
        self.real, self.room = real, room

    def write(self, b):
        if len(b) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(b)
        return self.real.write(b)

    def __getattr__(self, name):  # fileno, flush, close, ...
        return getattr(self.real, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.real.close()


@pytest.fixture
def full_disk(monkeypatch):
    real_fdopen = io.os.fdopen
    monkeypatch.setattr(io.os, "fdopen", lambda fd, mode="r", *a, **k: _FullDisk(real_fdopen(fd, mode, *a, **k), 1000))


def test_a_checkpoint_on_a_full_disk_is_an_oserror_naming_the_file(tmp_path, full_disk):
    path = tmp_path / "ckpt.pt"
    with pytest.raises(OSError) as e:
        io.atomic_torch_save({"w": torch.zeros(10_000)}, path)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(path)
    assert not isinstance(e.value, RuntimeError) and not path.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind


def test_train_stops_in_one_line_and_resumes(tmp_path, monkeypatch, capsys):
    from cvm_bench.commands import main

    out = tmp_path / "run"
    argv = ["train", "--task", "CVM-RoomCoverage-Easy-v1", "--steps", "256", "--num-envs", "8", "--out", str(out),
            "--no-progress", "--eval-episodes", "1", "--checkpoint-every", "1", "--set", "sim_backend=torch",
            "--set", "num_steps=16", "--set", 'env_kwargs={"max_episode_steps": 20}']
    real_write = io.atomic_write

    def atomic_write(path, write):  # the disk fills at the second checkpoint
        if str(path).endswith("ckpt_000002.pt"):
            return real_write(path, lambda f: write(_FullDisk(f, 100)))
        return real_write(path, write)

    monkeypatch.setattr(io, "atomic_write", atomic_write)
    monkeypatch.delenv("CVM_BENCH_DEBUG", raising=False)
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and "ckpt_000002.pt" in err[0], err
    monkeypatch.setattr(io, "atomic_write", real_write)
    assert main([*argv, "--resume"]) == 0  # from ckpt_000001.pt
    assert (out / "final.json").exists()
