"""posematcher.fileio: the one atomic-write helper (checkpoints, run files, BOP JSONs, exported weights)."""
from __future__ import annotations

import os

import pytest

from posematcher.data.bop import write_json
from posematcher.fileio import atomic_write, atomic_write_bytes, atomic_write_text


def test_writes_and_replaces(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_bytes(p, b"two")
    assert p.read_bytes() == b"two" and os.listdir(p.parent) == ["a.txt"]


def test_failed_write_keeps_the_old_file_and_no_temp(tmp_path):
    p = tmp_path / "a.json"
    atomic_write_text(p, "old")

    def broken(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(p, broken)
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["a.json"]


def test_bop_json_goes_through_it(tmp_path, monkeypatch):
    import posematcher.data.bop as bop

    seen = []
    monkeypatch.setattr(bop, "atomic_write_text", lambda path, text: seen.append((path, text)))
    write_json(tmp_path / "scene_gt.json", {"0": [1]})
    assert seen == [(tmp_path / "scene_gt.json", '{\n  "0": [1]\n}\n')]
