"""Snapshots of highway-env's objects as :class:`~dtcp_bench.world.scene.ActorSnapshot` rectangles, the
same corners as ``RoadObject.polygon()`` computed the cheaper of two bitwise-identical ways."""

from __future__ import annotations

import numpy as np

from dtcp_bench.types import ActorKind
from dtcp_bench.world.actors import actor_kind
from dtcp_bench.world.scene import ActorSnapshot

MIN_ACTORS_FOR_NUMPY_CORNERS = 16  # [] below this many actors, snapshot corners are cheaper in Python floats
_CORNER_SIGNS = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [1.0, -1.0]])  # rear-right ... front-right


def snapshots(objects: list) -> list[ActorSnapshot]:
    """Snapshots with each object's rectangle (LENGTH × WIDTH about its position and heading).

    Same corners as highway-env's ``RoadObject.polygon()`` (rear-right, rear-left, front-left, front-right in
    its frame), ``(c·lx − s·ly + x, s·lx + c·ly + y)`` with the sines and cosines from one numpy call each.
    """
    if not objects:
        return []
    pos = np.array([o.position for o in objects], dtype=float)
    heading = np.array([o.heading for o in objects], dtype=float)
    corners = _corners_scalar if len(objects) < MIN_ACTORS_FOR_NUMPY_CORNERS else _corners_numpy
    polygons = corners(objects, pos, heading)
    snaps = []
    for o, polygon, position, yaw in zip(objects, polygons, pos, heading.tolist(), strict=True):
        kind = getattr(o, "kind", None)
        snaps.append(
            ActorSnapshot(
                id=int(getattr(o, "actor_id", 0)),
                kind=kind if isinstance(kind, ActorKind) else actor_kind(o),
                polygon=polygon,
                position=position,
                heading=yaw,
                speed=float(o.speed),
            )
        )
    return snaps


def _corners_numpy(objects: list, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners in one elementwise numpy expression over all objects."""
    local = np.array([(o.LENGTH / 2, o.WIDTH / 2) for o in objects])[:, None, :] * _CORNER_SIGNS
    lx, ly = local[..., 0], local[..., 1]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    polygons = np.empty((len(objects), 4, 2))
    np.subtract(c * lx, s * ly, out=polygons[..., 0])
    np.add(s * lx, c * ly, out=polygons[..., 1])
    polygons += pos[:, None, :]
    return polygons


def _corners_scalar(objects: list, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The same corners from the same float operations in the same order, in Python floats one object at a
    time: for the few actors of a camera frame this beats a dozen small numpy calls, bit for bit the same."""
    cos, sin = np.cos(heading).tolist(), np.sin(heading).tolist()
    corners: list[float] = []
    for o, (x, y), c, s in zip(objects, pos.tolist(), cos, sin, strict=True):
        front, left = o.LENGTH / 2, o.WIDTH / 2
        rear, right = -front, -left
        corners += (c * rear - s * right + x, s * rear + c * right + y)
        corners += (c * rear - s * left + x, s * rear + c * left + y)
        corners += (c * front - s * left + x, s * front + c * left + y)
        corners += (c * front - s * right + x, s * front + c * right + y)
    return np.array(corners).reshape(-1, 4, 2)
