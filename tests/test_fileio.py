"""Atomic replacement of a file: readers see the old file or the whole new one."""

from __future__ import annotations

from pathlib import Path

import pytest

from mpc_zoo.fileio import replaced_atomically


def test_the_new_content_replaces_the_old_only_when_the_block_ends(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "table.csv"
    with replaced_atomically(target) as tmp:
        tmp.write_text("first")
        assert not target.exists()  # nothing at the real name until the block ends
    assert target.read_text() == "first"
    assert [p.name for p in target.parent.iterdir()] == ["table.csv"]


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "table.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"), replaced_atomically(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["table.csv"]
