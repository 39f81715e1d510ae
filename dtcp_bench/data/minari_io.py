"""Lossless conversion between our on-disk dataset and a Minari 0.5.4 dataset (an interchange format).

Needs the optional extra ``minari`` (``minari[hdf5]==0.5.4``: minari and h5py; no jax). Episodes are
written with the storage layer directly (``MinariStorage.new`` + ``update_episodes``): the ``DataCollector``
path needs jax, and ``create_dataset_from_buffers`` only writes under ``MINARI_DATASETS_PATH``.

Layout of an exported episode of N frames (Minari stores N+1 observations and infos, N actions)::

    observations  {image (N+1, H, W, 3) uint8, speed (N+1,) f32, command (N+1,) i8, target_point (N+1, 2) f32}
    actions       (N, 3) f32 (throttle, brake, steer)
    infos         {every other field the episode has, logged and derived: ego_pose, alpha, ..., (N+1, ...)}
    rewards       zeros (N,); terminations / truncations: only the last step, from the outcome

The (N+1)-th observation and info entry repeats frame N-1 (we record no observation after the last action);
``import_minari`` drops it. Images are stored raw (``jpeg_encoding=False``): pixels are exact. Fields an
episode lacks are absent from its infos, never zeros. The dataset metadata carries our schema version and
provenance under ``"dtcp_bench"``; each episode's metadata carries its id, fields and ``EpisodeMetadata``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from dtcp_bench.data.schema import (
    FIELDS,
    LOGGED_FIELDS,
    MANIFEST_FILE,
    SCHEMA_VERSION,
    DatasetError,
    EpisodeMetadata,
)
from dtcp_bench.data.writer import DatasetRoot, Episode, finished_episodes

OBSERVATION_FIELDS = ("image", "speed", "command", "target_point")
ACTION_FIELD = "action"
METADATA_KEY = "dtcp_bench"
DATA_FORMAT = "hdf5"
_NON_TERMINAL_OUTCOMES = frozenset({"timeout"})  # ended by the time limit: a truncation, not a termination


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise DatasetError(
            'Minari is not installed: pip install "dtcp-bench[minari]" (minari[hdf5]==0.5.4)'
        ) from None
    return minari


def _spaces(height: int, width: int) -> tuple[Any, Any]:
    from gymnasium import spaces

    inf = np.float32(np.inf)
    observation = spaces.Dict(
        {
            "image": spaces.Box(0, 255, (height, width, 3), np.uint8),
            "speed": spaces.Box(-inf, inf, (), np.float32),
            "command": spaces.Box(-1, 6, (), np.int8),
            "target_point": spaces.Box(-inf, inf, (2,), np.float32),
        }
    )
    action = spaces.Box(
        np.array([0.0, 0.0, -1.0], np.float32), np.array([1.0, 1.0, 1.0], np.float32), dtype=np.float32
    )
    return observation, action


def _with_final(array: np.ndarray) -> np.ndarray:
    """The (N, ...) array with its last frame repeated: Minari's N+1 observations / infos."""
    array = np.asarray(array)
    return np.ascontiguousarray(np.concatenate([array, array[-1:]], axis=0))


def _episode_buffer(index: int, episode: Episode) -> Any:
    from minari.data_collector import EpisodeBuffer

    n = episode.num_frames
    observations = {name: _with_final(episode.array(name)) for name in OBSERVATION_FIELDS}
    infos = {
        name: _with_final(episode.array(name))
        for name in sorted(episode.fields)
        if name not in OBSERVATION_FIELDS and name != ACTION_FIELD
    }
    outcome = str(episode.record["metadata"].get("outcome", ""))
    terminations = np.zeros(n, dtype=bool)
    truncations = np.zeros(n, dtype=bool)
    (truncations if outcome in _NON_TERMINAL_OUTCOMES else terminations)[-1] = True
    return EpisodeBuffer(
        id=index,
        observations=observations,
        actions=np.ascontiguousarray(episode.array(ACTION_FIELD)),
        rewards=np.zeros(n, dtype=np.float64),
        terminations=terminations,
        truncations=truncations,
        infos=infos,
    )


def export_minari(root: str | Path, dataset_id: str, out_dir: str | Path) -> Path:
    """Write every finished episode of the dataset ``root`` as the Minari dataset ``out_dir/dataset_id``.

    Returns that folder; ``minari.load_dataset(dataset_id)`` finds it when ``MINARI_DATASETS_PATH=out_dir``.
    """
    minari = _minari()
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.dataset.minari_storage import MinariStorage

    parse_dataset_id(dataset_id)  # raises on a malformed id
    root = Path(root)
    manifest_path = root / MANIFEST_FILE  # read only: the source root is never written
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    episodes = finished_episodes(root)
    if not episodes:
        raise DatasetError(f"{root}: no finished episodes to export")
    sizes = {tuple(int(d) for d in ep.record["fields"]["image"]["shape"][1:3]) for ep in episodes}
    if len(sizes) != 1:
        raise DatasetError(f"{root}: episodes have different image sizes {sorted(sizes)}; Minari needs one")
    ((height, width),) = sizes

    out = Path(out_dir) / dataset_id
    if out.exists():
        raise DatasetError(f"{out}: already exists; choose another dataset_id or out_dir")
    data_path = out / "data"
    data_path.mkdir(parents=True)
    try:
        observation_space, action_space = _spaces(height, width)
        storage = MinariStorage.new(
            data_path,
            observation_space=observation_space,
            action_space=action_space,
            data_format=DATA_FORMAT,
            jpeg_encoding=False,
        )
        agents = sorted({str(ep.record["metadata"].get("agent", "")) for ep in episodes} - {""})
        storage.update_metadata(
            {
                "dataset_id": dataset_id,
                "minari_version": minari.__version__,
                "algorithm_name": ",".join(agents) or "unknown",
                "description": (
                    "dtcp-bench expert demonstrations: camera image (exact uint8 HWC) and measurements as "
                    "observations, expert (throttle, brake, steer) as actions, other recorded fields as "
                    "infos. "
                    "The last observation/info entry of each episode repeats its last frame."
                ),
                METADATA_KEY: {
                    "schema_version": SCHEMA_VERSION,
                    "provenance": manifest.get("provenance", {}),
                    "source_num_episodes": len(episodes),
                    "source_num_frames": int(sum(ep.num_frames for ep in episodes)),
                    "observation_fields": list(OBSERVATION_FIELDS),
                    "action_field": ACTION_FIELD,
                },
            }
        )
        storage.update_episodes(_episode_buffer(i, ep) for i, ep in enumerate(episodes))
        storage.update_episode_metadata(
            {
                "dtcp_episode_id": ep.episode_id,
                "dtcp_num_frames": ep.num_frames,
                "dtcp_fields": json.dumps(sorted(ep.fields)),
                "dtcp_metadata": json.dumps(ep.record["metadata"], sort_keys=True),
            }
            for ep in episodes
        )
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return out


def _data_path(path_or_id: str | Path) -> Path:
    path = Path(path_or_id)
    for candidate in (path / "data", path):
        if (candidate / "metadata.json").is_file():
            return candidate
    _minari()
    from minari.storage.datasets_root_dir import get_dataset_path

    candidate = Path(get_dataset_path(str(path_or_id))) / "data"
    if (candidate / "metadata.json").is_file():
        return candidate
    raise DatasetError(
        f"{path_or_id}: not a Minari dataset folder, nor a local dataset id under MINARI_DATASETS_PATH"
    )


def import_minari(path_or_id: str | Path, out_root: str | Path) -> Path:
    """Read a Minari dataset written by :func:`export_minari` back into our format under ``out_root``.

    The logged fields are written through ``EpisodeWriter`` (which re-derives the future labels); the derived
    fields stored in the Minari infos must equal the re-derived ones, else :class:`DatasetError`.
    """
    _minari()
    from minari.dataset.minari_storage import MinariStorage

    data_path = _data_path(path_or_id)
    storage = MinariStorage.read(data_path)
    info = storage.metadata.get(METADATA_KEY)
    if not isinstance(info, dict) or info.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(
            f"{data_path}: key {METADATA_KEY!r}: expected a dtcp-bench export of schema {SCHEMA_VERSION}, "
            f"got {info!r}"
        )
    root = DatasetRoot(out_root, provenance=info.get("provenance", {}))
    indices = list(range(storage.total_episodes))
    for raw, meta in zip(storage.get_episodes(indices), storage.get_episode_metadata(indices), strict=True):
        episode_id = str(meta["dtcp_episode_id"])
        n = int(meta["dtcp_num_frames"])
        fields = set(json.loads(meta["dtcp_fields"]))
        arrays: dict[str, np.ndarray] = {
            name: np.asarray(raw["observations"][name]) for name in OBSERVATION_FIELDS
        }
        arrays[ACTION_FIELD] = np.asarray(raw["actions"])
        arrays.update({name: np.asarray(value) for name, value in (raw["infos"] or {}).items()})
        where = f"{data_path} episode {episode_id!r}"
        if set(arrays) != fields:
            raise DatasetError(f"{where}: fields {sorted(arrays)} differ from the recorded {sorted(fields)}")
        arrays = {name: a if name == ACTION_FIELD else a[:n] for name, a in arrays.items()}
        for name, a in arrays.items():
            if len(a) != n:
                raise DatasetError(f"{where}: field {name!r}: expected {n} frames, got {len(a)}")
        writer = root.writer(episode_id)
        logged = sorted(name for name in arrays if name in LOGGED_FIELDS)
        for i in range(n):
            writer.add({name: arrays[name][i] for name in logged})
        written = writer.close(EpisodeMetadata.from_json(json.loads(meta["dtcp_metadata"])))
        for name in sorted(set(arrays) - set(logged)):
            again = np.load(written / f"{name}.npy")
            if again.dtype != np.dtype(FIELDS[name].dtype) or not np.array_equal(again, arrays[name]):
                raise DatasetError(
                    f"{where}: derived field {name!r} differs from the one re-derived on import"
                )
    root.update_manifest()
    return Path(out_root)
