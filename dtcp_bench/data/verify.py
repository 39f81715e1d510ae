"""Check a dataset on disk: every file present, loadable, of the schema's dtype and shape, and unchanged."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dtcp_bench.data.schema import (
    EPISODE_FILE,
    EPISODES_DIR,
    FIELDS,
    MANIFEST_FILE,
    REQUIRED_LOGGED,
    SCHEMA_VERSION,
    TEMP_PREFIX,
)
from dtcp_bench.data.writer import sha256_file


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a dataset: the file, a short kind (``checksum``, ``truncated``, ...), details."""

    path: Path
    kind: str
    detail: str

    def __str__(self) -> str:
        return f"{self.path}: {self.kind}: {self.detail}"


def verify(root: str | Path, checksums: bool = True) -> list[Problem]:
    """All problems found under ``root`` (an empty list: the dataset is sound).

    Checks the manifest against the episodes on disk, each ``episode.json`` against its files, each ``.npy``
    header (dtype, shape, size on disk: a truncated file is caught without reading it) and, with
    ``checksums``, each file's sha256.
    """
    root = Path(root)
    problems: list[Problem] = []
    episodes_dir = root / EPISODES_DIR
    manifest_path = root / MANIFEST_FILE
    manifest: dict | None = None
    if not manifest_path.is_file():
        problems.append(Problem(manifest_path, "missing", "no manifest; run DatasetRoot.update_manifest()"))
    else:
        try:
            manifest = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as e:
            problems.append(Problem(manifest_path, "corrupt", f"not valid JSON ({e})"))
    if not episodes_dir.is_dir():
        problems.append(Problem(episodes_dir, "missing", "no episodes folder"))
        return problems
    on_disk = sorted(p for p in episodes_dir.iterdir() if not p.name.startswith(TEMP_PREFIX))
    for temp in sorted(p for p in episodes_dir.iterdir() if p.name.startswith(TEMP_PREFIX)):
        problems.append(
            Problem(temp, "unfinished", "left by a killed write; DatasetRoot.cleanup() removes it")
        )
    listed = dict(manifest.get("episodes", {})) if manifest else {}
    for episode_id in sorted(set(listed) - {p.name for p in on_disk}):
        problems.append(Problem(episodes_dir / episode_id, "missing", "listed in the manifest, not on disk"))
    for path in on_disk:
        if manifest is not None and path.name not in listed:
            problems.append(Problem(path, "unlisted", "not in the manifest; run update_manifest()"))
        problems += _verify_episode(path, listed.get(path.name), checksums)
    return problems


def _verify_episode(path: Path, listed: dict | None, checksums: bool) -> list[Problem]:
    record_path = path / EPISODE_FILE
    try:
        record = json.loads(record_path.read_text())
    except FileNotFoundError:
        return [Problem(record_path, "missing", "episode folder without its episode.json")]
    except json.JSONDecodeError as e:
        return [Problem(record_path, "corrupt", f"not valid JSON ({e})")]
    problems: list[Problem] = []
    if record.get("schema_version") != SCHEMA_VERSION:
        problems.append(
            Problem(
                record_path,
                "schema",
                f"expected version {SCHEMA_VERSION}, got {record.get('schema_version')}",
            )
        )
    if listed is not None and checksums and listed.get("episode_json_sha256") != sha256_file(record_path):
        problems.append(Problem(record_path, "checksum", "differs from the manifest's sha256"))
    files: dict = record.get("fields", {})
    num_frames = int(record.get("num_frames", -1))
    for name in sorted(REQUIRED_LOGGED - set(files)):
        problems.append(Problem(record_path, "missing", f"required field {name!r} not listed"))
    for name in sorted(set(files) - set(FIELDS)):
        problems.append(Problem(record_path, "schema", f"unknown field {name!r}"))
    image_shape = files.get("image", {}).get("shape", [0, 0, 0, 3])
    height, width = int(image_shape[1]), int(image_shape[2])
    for name, info in sorted(files.items()):
        file = path / f"{name}.npy"
        if not file.is_file():
            problems.append(Problem(file, "missing", f"field {name!r} listed in episode.json"))
            continue
        try:
            array = np.load(file, mmap_mode="r")
        except (ValueError, OSError, EOFError) as e:  # truncated data or a damaged header
            problems.append(Problem(file, "truncated", f"cannot be memory-mapped ({e})"))
            continue
        if name in FIELDS:
            expected = (num_frames, *FIELDS[name].frame_shape(height, width))
            if tuple(array.shape) != expected or str(array.dtype) != FIELDS[name].dtype:
                problems.append(
                    Problem(
                        file,
                        "shape",
                        f"expected {FIELDS[name].dtype} {expected}, got {array.dtype} {tuple(array.shape)}",
                    )
                )
        del array
        if file.stat().st_size != info.get("bytes"):
            problems.append(
                Problem(file, "size", f"expected {info.get('bytes')} bytes, got {file.stat().st_size}")
            )
        if checksums and sha256_file(file) != info.get("sha256"):
            problems.append(Problem(file, "checksum", "sha256 differs from episode.json's"))
    return problems
