"""Atomic writes (hybridrl.files): a file or directory replaces its destination whole, a
failed write leaves the old one as it was, and nothing temporary is left behind."""

from __future__ import annotations

import json

import pytest
import torch

from hybridrl.files import atomic_write, torch_save_atomic, write_json


def test_file_and_directory_replace_their_destination_whole(tmp_path):
    f = tmp_path / "a" / "state.json"
    write_json(f, {"k": 1})
    write_json(f, {"k": 2})
    assert json.loads(f.read_text()) == {"k": 2}
    d = tmp_path / "dataset"

    def make(n):
        def write(tmp):
            tmp.mkdir()
            for i in range(n):
                (tmp / f"part{i}").write_text(str(i))
        return write
    atomic_write(d, make(3))
    atomic_write(d, make(1))  # an existing directory is replaced, not merged
    assert sorted(p.name for p in d.iterdir()) == ["part0"]
    torch_save_atomic({"w": torch.ones(2)}, tmp_path / "ck.pt")
    assert torch.equal(torch.load(tmp_path / "ck.pt", weights_only=True)["w"], torch.ones(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "ck.pt", "dataset"]


def test_a_failed_write_leaves_the_old_file(tmp_path):
    f = tmp_path / "state.json"
    write_json(f, {"k": 1})

    def broken(tmp):
        tmp.write_text('{"k": ')  # half-written, then the run dies
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(f, broken)
    assert json.loads(f.read_text()) == {"k": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]
