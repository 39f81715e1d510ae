"""The on-disk dataset schema: per-frame fields (dtype, shape), derived future labels and episode metadata.

Layout (one folder per finished episode, one ``.npy`` per field, frame axis first)::

    ROOT/manifest.json                      schema version, provenance, counts, sizes, checksums
    ROOT/episodes/<episode_id>/episode.json metadata, fields present, frame count, sha256 per file
    ROOT/episodes/<episode_id>/<field>.npy  (N, *shape) array, loadable with ``np.load(mmap_mode="r")``
    ROOT/episodes/.tmp-*                    an episode being written (or a killed write: ``cleanup()``)

Fields an agent does not expose (a rule-based expert has no value or latent) are **absent**, never zeros:
``episode.json["fields"]`` lists the ones an episode has. Poses and points are in metres; the ego frame is the
environment's (``RouteDriveEnv._ego_frame``): x forward, y to the right, the same frame as ``target_point``.
Imports neither torch nor gymnasium.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dtcp_bench.errors import DtcpBenchError

SCHEMA_VERSION = 1

FUTURE_STEPS = 4  # number of future labels per frame (TCP: +0.5, +1.0, +1.5, +2.0 s)
FUTURE_SPACING = 0.5  # [s] between two future labels
DEFAULT_FRAME_RATE = 10.0  # [Hz] one frame per policy step of RouteDriveEnv's default config
LATENT_DIM = 256  # Roach's shared-trunk feature (tcp_dtcp.md §1.8)

EPISODE_FILE = "episode.json"
MANIFEST_FILE = "manifest.json"
EPISODES_DIR = "episodes"
TEMP_PREFIX = ".tmp-"
EPISODE_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.=-]*$")

Dim = int | str  # "H" and "W" are the image height and width, fixed per episode by its first frame


class DatasetError(DtcpBenchError):
    """A dataset on disk, or a frame handed to the writer, does not match the schema."""


class MissingFieldError(DatasetError):
    """A field a consumer needs is absent from an episode (its agent did not expose it)."""


@dataclass(frozen=True)
class FieldSpec:
    """One per-frame array: stored as ``<name>.npy`` of shape ``(N, *shape)`` and this dtype."""

    name: str
    dtype: str
    shape: tuple[Dim, ...]
    required: bool  # every episode has it (else: present only when the agent exposes it)
    derived: bool  # computed by the writer at ``close`` from the logged fields, never passed to ``add``
    doc: str

    def frame_shape(self, height: int, width: int) -> tuple[int, ...]:
        sizes = {"H": height, "W": width}
        return tuple(sizes[d] if isinstance(d, str) else d for d in self.shape)


_FIELDS = (
    FieldSpec("image", "uint8", ("H", "W", 3), True, False, "camera RGB, exact pixels (no lossy encoding)"),
    FieldSpec("semantic", "uint8", ("H", "W"), False, False, "per-pixel SemanticClass"),
    FieldSpec("instance", "int32", ("H", "W"), False, False, "per-pixel actor id (0: none)"),
    FieldSpec("speed", "float32", (), True, False, "ego speed [m/s]"),
    FieldSpec("command", "int8", (), True, False, "RoadOption value (LEFT=1 .. CHANGELANERIGHT=6, VOID=-1)"),
    FieldSpec("target_point", "float32", (2,), True, False, "next route keypoint, ego frame [m]"),
    FieldSpec("ego_pose", "float32", (3,), True, False, "world x [m], y [m], heading [rad]"),
    FieldSpec("action", "float32", (3,), True, False, "expert control (throttle, brake, steer)"),
    FieldSpec("alpha", "float32", (2,), False, False, "expert Beta α of (acc, steer) (TCP action_mu)"),
    FieldSpec("beta", "float32", (2,), False, False, "expert Beta β of (acc, steer) (TCP action_sigma)"),
    FieldSpec("value", "float32", (), False, False, "expert value head"),
    FieldSpec("latent", "float32", (LATENT_DIM,), False, False, "expert 256-d feature"),
    FieldSpec(
        "perturbed",
        "uint8",
        (),
        False,
        False,
        "1 while the executed steer carried a recovery-data offset (the action stored is the clean one)",
    ),
    FieldSpec(
        "expert_reason",
        "int8",
        (),
        False,
        False,
        "what bound the expert's speed this frame, an index into schema.EXPERT_REASONS (rule-based expert)",
    ),
    FieldSpec(
        "future_waypoints",
        "float32",
        (FUTURE_STEPS, 2),
        True,
        True,
        "future ego positions at +0.5..+2.0 s in this frame's ego frame [m]",
    ),
    FieldSpec("future_action", "float32", (FUTURE_STEPS, 3), True, True, "expert control at +0.5..+2.0 s"),
    FieldSpec("future_alpha", "float32", (FUTURE_STEPS, 2), False, True, "expert α at +0.5..+2.0 s"),
    FieldSpec("future_beta", "float32", (FUTURE_STEPS, 2), False, True, "expert β at +0.5..+2.0 s"),
    FieldSpec("future_latent", "float32", (FUTURE_STEPS, LATENT_DIM), False, True, "latent at +0.5..+2.0 s"),
    FieldSpec(
        "future_valid",
        "uint8",
        (),
        True,
        True,
        "1 when all future labels lie inside the episode; else 0 (labels padded with the last frame's)",
    ),
)

# What bound a rule-based expert's target speed (its ``debug["reason"]``, by prefix), for diagnostics such as
# "brake recall on red-light frames". The order is the stored code; append only.
EXPERT_REASONS: tuple[str, ...] = (
    "limit",  # the speed limit
    "curve",  # a curve ahead
    "red",  # a red light (red, red_late)
    "yellow",  # stopping at a yellow light
    "stop_sign",  # a stop sign (approach and hold)
    "yield",  # giving way at a junction
    "vehicle",  # an actor in the corridor, by kind
    "cyclist",
    "pedestrian",
    "obstacle",
    "passing",  # passing a static obstacle at reduced speed
    "other",  # any reason string not listed above
)
_REASON_PREFIXES = (
    ("red", "red"),
    ("yellow", "yellow"),
    ("stop_sign", "stop_sign"),
    ("yield", "yield"),
    ("actor:vehicle", "vehicle"),
    ("actor:cyclist", "cyclist"),
    ("actor:pedestrian", "pedestrian"),
    ("actor:obstacle", "obstacle"),
    ("passing", "passing"),
    ("curve", "curve"),
    ("limit", "limit"),
)


def reason_code(reason: str) -> int:
    """The ``expert_reason`` code of an expert's reason string (``"actor:pedestrian:17"`` → pedestrian)."""
    for prefix, name in _REASON_PREFIXES:
        if reason.startswith(prefix):
            return EXPERT_REASONS.index(name)
    return EXPERT_REASONS.index("other")


FIELDS: dict[str, FieldSpec] = {f.name: f for f in _FIELDS}
LOGGED_FIELDS: dict[str, FieldSpec] = {n: f for n, f in FIELDS.items() if not f.derived}
REQUIRED_LOGGED = frozenset(n for n, f in LOGGED_FIELDS.items() if f.required)
# derived field -> the logged field it is a future copy of (waypoints come from ego_pose, valid from nothing)
FUTURE_OF: dict[str, str] = {
    "future_action": "action",
    "future_alpha": "alpha",
    "future_beta": "beta",
    "future_latent": "latent",
}


def future_stride(frame_rate: float) -> int:
    """Frames between two future labels: 0.5 s at ``frame_rate`` [Hz] (5 at 10 Hz)."""
    stride = FUTURE_SPACING * frame_rate
    if stride < 1 or abs(stride - round(stride)) > 1e-6:
        raise DatasetError(
            f"frame_rate_hz: expected a rate at which {FUTURE_SPACING} s is a whole number of frames "
            f"(e.g. 2, 10, 20 Hz), got {frame_rate!r}"
        )
    return round(stride)


@dataclass(frozen=True)
class EpisodeMetadata:
    """What an episode was: written into ``episode.json`` next to its arrays."""

    route_id: str
    town: str
    weather: str  # Weather value; episode-level (the env draws it once per episode)
    seeds: Mapping[str, int]  # e.g. {"env": 3, "agent": 0}
    outcome: str  # e.g. "completed", "collision", "timeout", "blocked"
    driving_score: float | None = None  # [0, 100] when the collector scored the route
    agent: str = ""  # expert name (e.g. "roach", "rule_based")
    frame_rate_hz: float = DEFAULT_FRAME_RATE  # [Hz] frames per simulated second
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["seeds"] = {str(k): int(v) for k, v in self.seeds.items()}
        data["extra"] = dict(self.extra)
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> EpisodeMetadata:
        return cls(**dict(data))


def ego_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (..., 2) in the ego frame of ``pose`` (..., 3) = (x, y, heading): x forward, y right [m].

    Same rotation as ``RouteDriveEnv._ego_frame`` (highway-env's y axis points down, heading clockwise).
    """
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    d = np.asarray(points, dtype=np.float64) - pose[..., :2]
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def future_indices(num_frames: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """For each frame, the indices (N, 4) of its future frames (clamped to the last) and a validity flag."""
    base = np.arange(num_frames)[:, None] + stride * np.arange(1, FUTURE_STEPS + 1)[None, :]
    valid = (base[:, -1] < num_frames).astype(np.uint8)
    return np.minimum(base, num_frames - 1), valid


def derive_future(logged: Mapping[str, np.ndarray], frame_rate: float) -> dict[str, np.ndarray]:
    """The derived fields of an episode from its logged arrays (only futures of fields it has)."""
    poses = np.asarray(logged["ego_pose"], dtype=np.float64)
    idx, valid = future_indices(len(poses), future_stride(frame_rate))
    waypoints = ego_frame(poses[idx, :2], poses[:, None, :])
    out = {"future_waypoints": waypoints.astype(np.float32), "future_valid": valid}
    for derived, source in FUTURE_OF.items():
        if source in logged:
            out[derived] = np.ascontiguousarray(np.asarray(logged[source])[idx], dtype=FIELDS[derived].dtype)
    return out
