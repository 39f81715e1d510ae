"""Atomic, resumable episode writing and the dataset root (manifest, resume, cleanup of killed writes).

An episode is buffered in memory, then written to a temporary folder beside its final place and moved there
with one ``os.replace``: a reader sees either a whole episode or none. Finished episodes are never rewritten.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtcp_bench.data.schema import (
    EPISODE_FILE,
    EPISODE_ID_PATTERN,
    EPISODES_DIR,
    FIELDS,
    LOGGED_FIELDS,
    MANIFEST_FILE,
    REQUIRED_LOGGED,
    SCHEMA_VERSION,
    TEMP_PREFIX,
    DatasetError,
    EpisodeMetadata,
    MissingFieldError,
    derive_future,
)
from dtcp_bench.errors import UnknownNameError
from dtcp_bench.fileio import atomic_write_text, sha256_file
from dtcp_bench.types import RoadOption

logger = logging.getLogger(__name__)
# provenance keys that may change when a collection is resumed (recorded in the manifest's "resumed_with"):
# a new commit of the code; everything that decides what an episode contains must match
RESUMABLE_PROVENANCE = frozenset({"git_sha"})


def dataset_error(file: str | Path, key: str, expected: str, got: object) -> DatasetError:
    """A DatasetError in the harness's idiom: the file, the key, what was expected and what came."""
    return DatasetError(f"{file}: key '{key}': expected {expected}, got {got!r}.")


def read_json_file(path: Path, expected: str = "a JSON object") -> dict[str, Any]:
    """A dataset JSON file that must hold an object: a DatasetError naming it when it is unreadable."""
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise dataset_error(path, "<file>", expected, "no such file") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise dataset_error(path, "<file>", f"{expected} (valid UTF-8 JSON)", f"{exc}") from None
    if not isinstance(data, dict):
        raise dataset_error(path, "<file>", expected, f"a JSON {type(data).__name__}")
    return data


def temp_episode_dir(episodes: Path, episode_id: str) -> Path:
    """Where an episode is assembled before one ``os.replace`` puts it in place: unique to this process and
    call, and named so that :meth:`DatasetRoot.cleanup` removes it if the write never finishes."""
    return episodes / f"{TEMP_PREFIX}{episode_id}.{os.getpid()}.{uuid.uuid4().hex[:8]}"


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def check_episode_record(record: dict[str, Any], path: Path) -> dict[str, Any]:
    """``record`` (an ``episode.json``) when its keys have the schema's types, else a DatasetError naming the
    key. Readers index these keys directly, so a damaged file is refused here rather than deep inside."""
    if record.get("schema_version") != SCHEMA_VERSION:
        raise dataset_error(path, "schema_version", str(SCHEMA_VERSION), record.get("schema_version"))
    if not isinstance(record.get("episode_id"), str) or not record["episode_id"]:
        raise dataset_error(path, "episode_id", "the episode's id (text)", record.get("episode_id"))
    if not _is_count(record.get("num_frames")):
        raise dataset_error(path, "num_frames", "an integer >= 0", record.get("num_frames"))
    files = record.get("fields")
    if not isinstance(files, dict):
        raise dataset_error(path, "fields", "a table of field name -> file info", files)
    for name, info in files.items():
        if not isinstance(info, dict):
            raise dataset_error(path, f"fields.{name}", "a table with dtype, shape, bytes, sha256", info)
        shape = info.get("shape")
        if not isinstance(shape, list) or not all(_is_count(d) for d in shape) or not shape:
            raise dataset_error(path, f"fields.{name}.shape", "a list of integers >= 0", shape)
        if not _is_count(info.get("bytes")):
            raise dataset_error(path, f"fields.{name}.bytes", "an integer >= 0", info.get("bytes"))
        if not isinstance(info.get("sha256"), str):
            raise dataset_error(path, f"fields.{name}.sha256", "a sha256 hex digest", info.get("sha256"))
    image = files.get("image")
    if image is not None and len(image["shape"]) != 4:
        raise dataset_error(path, "fields.image.shape", "[frames, height, width, 3]", image["shape"])
    if not isinstance(record.get("metadata"), dict):
        raise dataset_error(path, "metadata", "a table of episode metadata", record.get("metadata"))
    return record


def _write_json_atomic(path: Path, data: Any) -> None:
    text = json.dumps(data, indent=2, sort_keys=True)
    atomic_write_text(path, text, fsync=True, prefix=TEMP_PREFIX, suffix="")


class EpisodeWriter:
    """Buffers one episode's frames and writes them atomically into ``root/episodes/<episode_id>/``.

    ``add(frame)`` takes a dict of logged fields (``schema.LOGGED_FIELDS``); the first frame fixes which
    optional fields the episode has and the image size. ``close(metadata)`` derives the future labels and
    writes the episode; it returns the episode's folder.
    """

    def __init__(self, root: str | Path, episode_id: str | None = None) -> None:
        self.root = Path(root)
        self.episode_id = episode_id if episode_id is not None else uuid.uuid4().hex
        if not EPISODE_ID_PATTERN.match(self.episode_id):
            raise DatasetError(
                f"episode_id: expected letters, digits and '_.=-' (not starting with '.'), "
                f"got {self.episode_id!r}"
            )
        self.final_dir = self.root / EPISODES_DIR / self.episode_id
        if self.final_dir.exists():
            raise DatasetError(f"{self.final_dir}: episode {self.episode_id!r} is already finished")
        self._frames: dict[str, list[np.ndarray]] = {}
        self._size: tuple[int, int] | None = None
        self._closed = False

    def __len__(self) -> int:
        return len(self._frames.get("image", []))

    @property
    def fields(self) -> frozenset[str]:
        return frozenset(self._frames)

    def add(self, frame: Mapping[str, Any]) -> None:
        if self._closed:
            raise DatasetError(f"episode {self.episode_id!r}: add() after close()")
        index = len(self)
        unknown = set(frame) - set(LOGGED_FIELDS)
        for name in sorted(unknown):
            where = f"episode {self.episode_id!r} frame {index}"
            if name in FIELDS:
                raise DatasetError(f"{where}: field {name!r} is derived by the writer; do not pass it")
            raise UnknownNameError("frame field", name, LOGGED_FIELDS, where=where)
        if index == 0:
            missing = REQUIRED_LOGGED - set(frame)
            if missing:
                raise DatasetError(
                    f"episode {self.episode_id!r} frame 0: missing required fields {sorted(missing)}"
                )
            image = np.asarray(frame["image"])
            if image.ndim != 3:
                raise DatasetError(f"episode {self.episode_id!r} frame 0: image must be (H, W, 3)")
            self._size = (int(image.shape[0]), int(image.shape[1]))
            self._frames = {name: [] for name in frame}
        elif set(frame) != set(self._frames):
            raise DatasetError(
                f"episode {self.episode_id!r} frame {index}: fields {sorted(frame)} differ from frame 0's "
                f"{sorted(self._frames)}; every frame of an episode must have the same fields"
            )
        assert self._size is not None
        converted = {}
        for name, value in frame.items():
            spec = FIELDS[name]
            array = np.asarray(value)
            if spec.shape == () and array.shape == (1,):  # the env's speed is (1,)
                array = array.reshape(())
            expected = spec.frame_shape(*self._size)
            if array.shape != expected:
                raise DatasetError(
                    f"episode {self.episode_id!r} frame {index}: field {name!r}: expected shape {expected}, "
                    f"got {array.shape}"
                )
            if name == "image" and array.dtype != np.uint8:
                raise DatasetError(
                    f"episode {self.episode_id!r} frame {index}: image: expected uint8, got {array.dtype}"
                )
            converted[name] = array.astype(spec.dtype, copy=True)
        command = int(converted["command"])
        if command not in {o.value for o in RoadOption}:
            raise DatasetError(
                f"episode {self.episode_id!r} frame {index}: command: expected a RoadOption value "
                f"{[o.value for o in RoadOption]}, got {command}"
            )
        for name, array in converted.items():
            self._frames[name].append(array)

    def close(self, metadata: EpisodeMetadata) -> Path:
        if self._closed:
            raise DatasetError(f"episode {self.episode_id!r}: closed twice")
        if len(self) == 0:
            raise DatasetError(f"episode {self.episode_id!r}: no frames to write")
        logged = {name: np.stack(values) for name, values in self._frames.items()}
        arrays = {**logged, **derive_future(logged, metadata.frame_rate_hz)}
        episodes = self.root / EPISODES_DIR
        episodes.mkdir(parents=True, exist_ok=True)
        tmp = temp_episode_dir(episodes, self.episode_id)
        tmp.mkdir()
        files: dict[str, dict[str, Any]] = {}
        for name in sorted(arrays):
            path = tmp / f"{name}.npy"
            with open(path, "wb") as f:
                np.save(f, np.ascontiguousarray(arrays[name], dtype=FIELDS[name].dtype))
                f.flush()
                os.fsync(f.fileno())
            files[name] = {
                "dtype": FIELDS[name].dtype,
                "shape": list(arrays[name].shape),
                "bytes": path.stat().st_size,
                "sha256": sha256_file(path),
            }
        record = {
            "schema_version": SCHEMA_VERSION,
            "episode_id": self.episode_id,
            "num_frames": len(self),
            "fields": files,
            "metadata": metadata.to_json(),
            "written_at": time.time(),
        }
        _write_json_atomic(tmp / EPISODE_FILE, record)
        if self.final_dir.exists():  # another process finished the same episode meanwhile: keep theirs
            shutil.rmtree(tmp)
            raise DatasetError(f"{self.final_dir}: episode {self.episode_id!r} is already finished")
        os.replace(tmp, self.final_dir)
        self._closed = True
        self._frames = {}
        logger.info("wrote episode %s (%d frames)", self.episode_id, record["num_frames"])
        return self.final_dir


@dataclass(frozen=True)
class Episode:
    """A finished episode opened for reading: its record and its arrays, memory-mapped."""

    path: Path
    record: dict[str, Any]

    @property
    def episode_id(self) -> str:
        return str(self.record["episode_id"])

    @property
    def num_frames(self) -> int:
        return int(self.record["num_frames"])

    @property
    def fields(self) -> frozenset[str]:
        return frozenset(self.record["fields"])

    @property
    def metadata(self) -> EpisodeMetadata:
        return EpisodeMetadata.from_json(self.record["metadata"])

    def array(self, name: str, mmap: bool = True) -> np.ndarray:
        """The field's (N, ...) array; :class:`MissingFieldError` naming the episode when it is absent."""
        if name not in self.record["fields"]:
            if name not in FIELDS:
                raise UnknownNameError("field", name, FIELDS, where=str(self.path / EPISODE_FILE))
            raise MissingFieldError(
                f"{self.path / EPISODE_FILE}: episode {self.episode_id!r} has no field {name!r} "
                f"(its agent {self.record['metadata'].get('agent', '')!r} does not expose it); "
                f"it has {sorted(self.record['fields'])}"
            )
        file = self.path / f"{name}.npy"
        try:
            return np.load(file, mmap_mode="r" if mmap else None)
        except FileNotFoundError:
            raise dataset_error(
                file, f"fields.{name}", "the field's .npy file (listed in episode.json)", "no such file"
            ) from None
        except (ValueError, OSError, EOFError) as exc:  # a truncated file or a damaged header
            raise dataset_error(file, f"fields.{name}", "a whole .npy file", f"unreadable ({exc})") from None


def load_episode(path: str | Path) -> Episode:
    path = Path(path)
    record_path = path / EPISODE_FILE
    if not record_path.is_file():
        raise DatasetError(f"{record_path}: missing; not a finished episode")
    record = check_episode_record(
        read_json_file(record_path, "an episode record (a JSON object)"), record_path
    )
    return Episode(path, record)


def finished_episodes(root: str | Path) -> list[Episode]:
    """The finished episodes under ``root``, in id order (reading only: no manifest is written)."""
    episodes_dir = Path(root) / EPISODES_DIR
    if not episodes_dir.is_dir():
        raise DatasetError(f"{episodes_dir}: missing; {root} is not a dataset root")
    return [
        load_episode(p)
        for p in sorted(episodes_dir.iterdir())
        if p.is_dir() and not p.name.startswith(TEMP_PREFIX) and (p / EPISODE_FILE).is_file()
    ]


def read_manifest(path: Path) -> dict[str, Any]:
    """A dataset root's manifest file, read and checked (without making the root, as DatasetRoot does)."""
    data = read_json_file(path, "a dataset manifest (a JSON object)")
    if not isinstance(data.get("provenance", {}), dict):
        raise dataset_error(path, "provenance", "a table", data.get("provenance"))
    if not isinstance(data.get("resumed_with", []), list):
        raise dataset_error(path, "resumed_with", "a list", data.get("resumed_with"))
    return data


class DatasetRoot:
    """A dataset folder: its finished episodes, its manifest and the provenance every writer must share.

    ``provenance`` (expert checkpoint hash, suite hash, seeds, git SHA, package versions, ...) is recorded in
    the manifest the first time; a later writer passing a different one is refused, so a resumed or parallel
    collection cannot mix experts or suites.
    """

    def __init__(self, root: str | Path, provenance: Mapping[str, Any] | None = None) -> None:
        self.root = Path(root)
        self.episodes_dir = self.root / EPISODES_DIR
        self.manifest_path = self.root / MANIFEST_FILE
        self.episodes_dir.mkdir(parents=True, exist_ok=True)
        with self._lock():
            existing = self.read_manifest()
            if existing is not None:
                if existing.get("schema_version") != SCHEMA_VERSION:
                    raise DatasetError(
                        f"{self.manifest_path}: key 'schema_version': expected {SCHEMA_VERSION}, "
                        f"got {existing.get('schema_version')!r}"
                    )
                stored = existing.get("provenance", {})
                self.provenance: dict[str, Any] = stored
                self.resumed_with: list[dict[str, Any]] = list(existing.get("resumed_with", []))
                if provenance is not None:
                    new = _jsonable(provenance)
                    differs = sorted(k for k in set(new) | set(stored) if new.get(k) != stored.get(k))
                    if [k for k in differs if k not in RESUMABLE_PROVENANCE]:
                        raise DatasetError(
                            f"{self.manifest_path}: key 'provenance': expected {stored!r} (the dataset's), "
                            f"got {new!r}; write into a new root for another expert, suite or code"
                        )
                    if differs:  # a new commit only: the episodes already written stay; the manifest says so
                        logger.warning(
                            "%s: resuming with %s changed (recorded)", self.root, ", ".join(differs)
                        )
                        self.resumed_with.append({k: new.get(k) for k in differs})
                        self._write_manifest()
            else:
                self.provenance = _jsonable(provenance or {})
                self.resumed_with = []
                self._write_manifest()

    def writer(self, episode_id: str | None = None) -> EpisodeWriter:
        return EpisodeWriter(self.root, episode_id)

    def finished_episode_ids(self) -> list[str]:
        """Ids of fully written episodes (listed in the manifest or not yet): skip these on resume."""
        return [episode.episode_id for episode in self.episodes()]

    def episodes(self) -> list[Episode]:
        return finished_episodes(self.root)

    def temp_dirs(self) -> list[Path]:
        return sorted(p for p in self.episodes_dir.iterdir() if p.name.startswith(TEMP_PREFIX))

    def cleanup(self) -> list[Path]:
        """Remove what killed writes left (temporary folders); finished episodes are untouched.

        Call it when no writer is running on this root (e.g. at the start of a collection).
        """
        removed = self.temp_dirs()
        for path in removed:
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
            logger.warning("removed an unfinished write: %s", path)
        return removed

    def read_manifest(self) -> dict[str, Any] | None:
        return read_manifest(self.manifest_path) if self.manifest_path.is_file() else None

    def update_manifest(self) -> dict[str, Any]:
        """Rescan the finished episodes (from any number of writers) and rewrite the manifest atomically."""
        with self._lock():
            return self._write_manifest()

    def _write_manifest(self) -> dict[str, Any]:
        episodes: dict[str, Any] = {}
        field_counts: dict[str, int] = {}
        for episode in self.episodes():
            files = episode.record["fields"]
            episodes[episode.episode_id] = {
                "num_frames": episode.num_frames,
                "bytes": int(sum(f["bytes"] for f in files.values())),
                "fields": sorted(files),
                "sha256": {name: f["sha256"] for name, f in files.items()},
                "episode_json_sha256": sha256_file(episode.path / EPISODE_FILE),
            }
            for name in files:
                field_counts[name] = field_counts.get(name, 0) + 1
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "provenance": self.provenance,
            "resumed_with": self.resumed_with,
            "num_episodes": len(episodes),
            "num_frames": int(sum(e["num_frames"] for e in episodes.values())),
            "total_bytes": int(sum(e["bytes"] for e in episodes.values())),
            "field_counts": dict(sorted(field_counts.items())),
            "episodes": episodes,
            "updated_at": time.time(),
        }
        _write_json_atomic(self.manifest_path, manifest)
        return manifest

    @contextlib.contextmanager
    def _lock(self) -> Iterator[None]:
        """An exclusive lock on the manifest, so writers in several processes merge instead of racing."""
        with open(self.root / ".manifest.lock", "a") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _jsonable(data: Mapping[str, Any]) -> dict[str, Any]:
    """The provenance as it reads back from JSON (tuples become lists), so comparisons are stable."""
    result: dict[str, Any] = json.loads(json.dumps(dict(data), sort_keys=True, default=str))
    return result
