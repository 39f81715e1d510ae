"""The shared file idioms: a failed atomic write leaves the old file whole and no temporary behind."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from dtcp_bench.fileio import atomic_write_bytes, atomic_write_text, sha256_file


class BoomError(Exception):
    pass


def test_atomic_write_replaces_whole_and_a_failed_write_changes_nothing(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "index.json"
    atomic_write_text(path, '{"a": 1}\n')
    assert path.read_text() == '{"a": 1}\n'
    atomic_write_text(path, '{"a": 2}\n', fsync=True)
    assert path.read_text() == '{"a": 2}\n'

    def broken_replace(src: str, dst: str) -> None:
        raise BoomError("disk went away")

    monkeypatch.setattr("dtcp_bench.fileio.os.replace", broken_replace)
    with pytest.raises(BoomError):
        atomic_write_bytes(path, b"half")
    assert path.read_text() == '{"a": 2}\n'  # the old file, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.json"]  # no temporary left behind


def test_a_dataset_temporary_is_named_by_its_prefix(tmp_path: Path, monkeypatch) -> None:
    seen: list[str] = []
    real = __import__("os").replace

    def spy(src: str, dst: str) -> None:
        seen.append(Path(src).name)
        real(src, dst)

    monkeypatch.setattr("dtcp_bench.fileio.os.replace", spy)
    atomic_write_text(tmp_path / "manifest.json", "{}", prefix=".tmp-", suffix="")
    assert seen[0].startswith(".tmp-manifest.json.") and not seen[0].endswith(".tmp")


def test_sha256_file_reads_in_chunks(tmp_path: Path) -> None:
    data = bytes(range(256)) * 9000  # over two 1 MiB chunks
    (tmp_path / "f").write_bytes(data)
    assert sha256_file(tmp_path / "f") == hashlib.sha256(data).hexdigest()
