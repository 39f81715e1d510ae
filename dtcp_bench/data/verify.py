"""Check a dataset on disk: every file present, loadable, of the schema's dtype and shape, and unchanged.

``verify`` lists every problem (``data verify``); ``check_for_training`` refuses a dataset that cannot be
trained on, before any work starts (``train``). Both read the JSON files defensively: a manifest or an
``episode.json`` of the wrong shape is a problem reported with its key, never a traceback.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtcp_bench.data.schema import (
    EPISODE_FILE,
    EPISODES_DIR,
    FIELDS,
    MANIFEST_FILE,
    REQUIRED_LOGGED,
    TEMP_PREFIX,
    DatasetError,
)
from dtcp_bench.data.writer import check_episode_record, read_json_file, sha256_file

log = logging.getLogger(__name__)

# Problems that do not stop training: a killed write's leftovers (readers skip them) and an episode the
# manifest does not list yet (a collection killed before it rewrote the manifest; its data are whole).
TRAINING_WARNINGS = frozenset({"unfinished", "unlisted"})


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a dataset: the file, a short kind (``checksum``, ``truncated``, ...), details."""

    path: Path
    kind: str
    detail: str

    def __str__(self) -> str:
        return f"{self.path}: {self.kind}: {self.detail}"


def _read_json(path: Path, what: str) -> tuple[dict[str, Any] | None, Problem | None]:
    try:
        return read_json_file(path, what), None
    except DatasetError as exc:
        return None, Problem(path, "corrupt", str(exc).split(": ", 1)[-1])


def _manifest_episodes(
    manifest: dict[str, Any], path: Path
) -> tuple[dict[str, dict[str, Any]], list[Problem]]:
    """The manifest's per-episode entries of the expected types, and a problem for each of another type."""
    problems: list[Problem] = []
    episodes = manifest.get("episodes", {})
    if not isinstance(episodes, dict):
        return {}, [
            Problem(
                path, "schema", f"key 'episodes': expected a table of episode id -> entry, got {episodes!r}"
            )
        ]
    listed: dict[str, dict[str, Any]] = {}
    for episode_id, entry in episodes.items():
        key = f"episodes.{episode_id}"
        if not isinstance(entry, dict):
            problems.append(Problem(path, "schema", f"key '{key}': expected a table, got {entry!r}"))
            continue
        frames = entry.get("num_frames")
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
            problems.append(
                Problem(path, "schema", f"key '{key}.num_frames': expected an integer >= 0, got {frames!r}")
            )
        sha = entry.get("sha256", {})
        if not isinstance(sha, dict):
            problems.append(
                Problem(
                    path, "schema", f"key '{key}.sha256': expected a table of field -> sha256, got {sha!r}"
                )
            )
            entry = {**entry, "sha256": {}}
        listed[str(episode_id)] = entry
    for key in ("num_episodes", "num_frames"):
        value = manifest.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            problems.append(Problem(path, "schema", f"key '{key}': expected an integer >= 0, got {value!r}"))
    return listed, problems


def verify(root: str | Path, checksums: bool = True) -> list[Problem]:
    """All problems found under ``root`` (an empty list: the dataset is sound).

    Checks the manifest against the episodes on disk (which episodes, their frame counts, fields and
    per-field sha256), each ``episode.json`` against its files, each ``.npy`` header (dtype, shape, size on
    disk: a truncated file is caught without reading it) and, with ``checksums``, each file's sha256.
    """
    root = Path(root)
    problems: list[Problem] = []
    episodes_dir = root / EPISODES_DIR
    manifest_path = root / MANIFEST_FILE
    manifest: dict[str, Any] | None = None
    if not root.is_dir():
        return [Problem(root, "missing", "no such dataset folder")]
    if not manifest_path.is_file():
        problems.append(Problem(manifest_path, "missing", "no manifest; run DatasetRoot.update_manifest()"))
    else:
        manifest, problem = _read_json(manifest_path, "a dataset manifest (a JSON object)")
        if problem is not None:
            problems.append(problem)
    if not episodes_dir.is_dir():
        problems.append(Problem(episodes_dir, "missing", "no episodes folder"))
        return problems
    on_disk = sorted(p for p in episodes_dir.iterdir() if not p.name.startswith(TEMP_PREFIX))
    for temp in sorted(p for p in episodes_dir.iterdir() if p.name.startswith(TEMP_PREFIX)):
        problems.append(
            Problem(temp, "unfinished", "left by a killed write; DatasetRoot.cleanup() removes it")
        )
    listed: dict[str, dict[str, Any]] = {}
    if manifest is not None:
        listed, found = _manifest_episodes(manifest, manifest_path)
        problems += found
    for episode_id in sorted(set(listed) - {p.name for p in on_disk}):
        problems.append(Problem(episodes_dir / episode_id, "missing", "listed in the manifest, not on disk"))
    for path in on_disk:
        if manifest is not None and path.name not in listed:
            problems.append(Problem(path, "unlisted", "not in the manifest; run update_manifest()"))
        problems += _verify_episode(path, listed.get(path.name), checksums)
    return problems


def _listed_mismatch(record: dict[str, Any], listed: dict[str, Any], manifest_key: str) -> list[str]:
    """What the manifest's entry says differently from the episode's own ``episode.json``."""
    files: dict[str, Any] = record["fields"]
    out = []
    if "num_frames" in listed and listed["num_frames"] != record["num_frames"]:
        out.append(
            f"key '{manifest_key}.num_frames': {listed['num_frames']!r}, "
            f"episode.json has {record['num_frames']}"
        )
    if "fields" in listed and sorted(map(str, listed["fields"] or [])) != sorted(files):
        out.append(f"key '{manifest_key}.fields': {listed['fields']!r}, episode.json has {sorted(files)}")
    sha = listed.get("sha256", {})
    for name in sorted(set(sha) | set(files)):
        if name not in files:
            out.append(f"key '{manifest_key}.sha256.{name}': a field episode.json does not have")
        elif sha.get(name) != files[name]["sha256"]:
            out.append(
                f"key '{manifest_key}.sha256.{name}': differs from episode.json's sha256 of {name}.npy"
            )
    return out


def _verify_episode(path: Path, listed: dict[str, Any] | None, checksums: bool) -> list[Problem]:
    record_path = path / EPISODE_FILE
    if not record_path.is_file():
        return [Problem(record_path, "missing", "episode folder without its episode.json")]
    raw, problem = _read_json(record_path, "an episode record (a JSON object)")
    if problem is not None or raw is None:
        return [problem] if problem is not None else []
    try:
        record = check_episode_record(raw, record_path)
    except DatasetError as exc:
        return [Problem(record_path, "schema", str(exc).split(": ", 1)[-1])]
    problems: list[Problem] = []
    manifest_key = f"episodes.{path.name}"
    if listed is not None:
        for detail in _listed_mismatch(record, listed, manifest_key):
            problems.append(
                Problem(
                    path.parent.parent / MANIFEST_FILE,
                    "checksum" if "sha256" in detail else "manifest",
                    detail,
                )
            )
        if checksums and listed.get("episode_json_sha256") != sha256_file(record_path):
            problems.append(Problem(record_path, "checksum", "differs from the manifest's sha256"))
    files: dict[str, Any] = record["fields"]
    num_frames = int(record["num_frames"])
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


def check_for_training(root: str | Path, checksums: bool = False) -> list[Problem]:
    """Refuse (DatasetError) a dataset a training run cannot trust; returns the problems it only warns about.

    Everything :func:`verify` finds is refused except :data:`TRAINING_WARNINGS`: an unreadable manifest, a
    missing, truncated or misshapen field file, an ``episode.json`` of the wrong shape, a manifest that
    disagrees with its episodes. Without ``checksums`` the files are not hashed (sizes and headers are still
    read), so the check costs milliseconds.
    """
    root = Path(root)
    problems = verify(root, checksums=checksums)
    refused = [p for p in problems if p.kind not in TRAINING_WARNINGS]
    warned = [p for p in problems if p.kind in TRAINING_WARNINGS]
    for problem in warned:
        log.warning("%s", problem)
    if refused:
        shown = "\n  ".join(str(p) for p in refused[:10])
        more = f"\n  ... and {len(refused) - 10} more" if len(refused) > 10 else ""
        raise DatasetError(
            f"{root}: expected a sound dataset to train on, got {len(refused)} problem(s) "
            f"(`dtcp-bench data verify --root {root}` lists them all):\n  {shown}{more}"
        )
    return warned
