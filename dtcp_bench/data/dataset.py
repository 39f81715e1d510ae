"""A torch Dataset over every frame of every episode of a dataset root: memory-mapped, random access.

Items are :class:`FrameItem` NamedTuples; the image is normalised in one place, :class:`Normalisation`.
This is the only module of ``dtcp_bench.data`` that imports torch.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset

from dtcp_bench.data.kernels import lookup_channels
from dtcp_bench.data.schema import FIELDS, FUTURE_STEPS, DatasetError, future_stride
from dtcp_bench.data.writer import Episode, finished_episodes
from dtcp_bench.errors import UnknownNameError
from dtcp_bench.types import RoadOption

NUM_COMMANDS = 6  # TCP's one-hot command: LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT, CHANGELANERIGHT

# FrameItem attribute -> stored field; the optional ones are None when not requested
_ITEM_FIELDS = {
    "speed": "speed",
    "target_point": "target_point",
    "action": "action",
    "future_waypoints": "future_waypoints",
    "future_action": "future_action",
    "alpha": "alpha",
    "beta": "beta",
    "value": "value",
    "latent": "latent",
    "future_alpha": "future_alpha",
    "future_beta": "future_beta",
    "future_latent": "future_latent",
    "reason": "expert_reason",
    "semantic": "semantic",
}
EXPERT_TARGETS = ("alpha", "beta", "value", "latent", "future_alpha", "future_beta", "future_latent")
# what a Roach-like expert provides and TCP distils; ``reason`` (the rule-based expert's) is for diagnostics
OPTIONAL_ITEM_FIELDS = (*EXPERT_TARGETS, "reason", "semantic")


@dataclass(frozen=True)
class Normalisation:
    """uint8 HWC RGB → float CHW: ``(pixel / 255 - mean) / std`` per channel.

    The defaults are the ImageNet statistics (torchvision's ResNet weights, which TCP's image encoder starts
    from, were trained on images normalised this way).
    """

    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # per-channel mean of pixel/255, RGB
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)  # per-channel std of pixel/255, RGB
    pixel_scale: float = 255.0  # uint8 range
    _table: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        chw = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).to(torch.float32)
        mean = torch.tensor(self.mean, dtype=torch.float32).view(3, 1, 1)
        std = torch.tensor(self.std, dtype=torch.float32).view(3, 1, 1)
        return (chw / self.pixel_scale - mean) / std

    def batch(self, images: np.ndarray) -> torch.Tensor:
        """(B, H, W, 3) uint8 → (B, 3, H, W) float32, the same values as ``self`` per image, laid out
        channels-last in memory (a permuted view of the normalised HWC array). A table lookup per byte
        (:func:`~dtcp_bench.data.kernels.lookup_channels`), about 4x faster than the arithmetic."""
        hwc = np.ascontiguousarray(images, dtype=np.uint8)
        if hwc.ndim != 4 or hwc.shape[-1] != len(self.mean):
            raise ValueError(f"expected (B, H, W, {len(self.mean)}) uint8 images, got shape {hwc.shape}")
        out = np.empty(hwc.shape, dtype=np.float32)
        lookup_channels(hwc.reshape(-1), self.table(), out.reshape(-1))
        return torch.from_numpy(out).permute(0, 3, 1, 2)

    def table(self) -> np.ndarray:
        """(256, 3) float32: the normalised value of each byte in each channel, by ``self``'s arithmetic."""
        table = self._table
        if table is None:
            values = torch.arange(256, dtype=torch.float32).view(256, 1)
            mean = torch.tensor(self.mean, dtype=torch.float32)
            std = torch.tensor(self.std, dtype=torch.float32)
            table = np.ascontiguousarray(((values / self.pixel_scale - mean) / std).numpy())
            object.__setattr__(self, "_table", table)  # a frozen dataclass: the cache is set once
        return table

    def invert(self, image: torch.Tensor) -> np.ndarray:
        """A normalised (3, H, W) tensor back to uint8 (H, W, 3) pixels (for looking at a batch)."""
        mean = torch.tensor(self.mean, dtype=image.dtype).view(3, 1, 1)
        std = torch.tensor(self.std, dtype=image.dtype).view(3, 1, 1)
        pixels = ((image * std + mean) * self.pixel_scale).round().clamp(0, 255).to(torch.uint8)
        return pixels.permute(1, 2, 0).numpy()


class FrameItem(NamedTuple):
    """One frame as a model sees it (a batch of them, after :func:`collate_frames`)."""

    image: torch.Tensor  # (3, H, W) float32, normalised
    speed: torch.Tensor  # () float32 [m/s]
    command: torch.Tensor  # (6,) float32 one-hot (RoadOption.one_hot_index)
    target_point: torch.Tensor  # (2,) float32, ego frame [m]
    action: torch.Tensor  # (3,) float32 expert (throttle, brake, steer)
    future_waypoints: torch.Tensor  # (4, 2) float32, ego frame [m]
    future_action: torch.Tensor  # (4, 3) float32
    alpha: torch.Tensor | None = None  # (2,)
    beta: torch.Tensor | None = None  # (2,)
    value: torch.Tensor | None = None  # ()
    latent: torch.Tensor | None = None  # (256,)
    future_alpha: torch.Tensor | None = None  # (4, 2)
    future_beta: torch.Tensor | None = None  # (4, 2)
    future_latent: torch.Tensor | None = None  # (4, 256)
    reason: torch.Tensor | None = None  # () int8, index into schema.EXPERT_REASONS
    semantic: torch.Tensor | None = None  # (h, w) int64 SemanticClass at the cell centres of semantic_size


def command_one_hot(command: int) -> torch.Tensor:
    """TCP's 6-way command vector: VOID → LANEFOLLOW, then index ``value - 1``."""
    one_hot = torch.zeros(NUM_COMMANDS, dtype=torch.float32)
    one_hot[RoadOption(int(command)).one_hot_index()] = 1.0
    return one_hot


def command_one_hot_batch(commands: np.ndarray) -> torch.Tensor:
    """:func:`command_one_hot` of an array of RoadOption values at once, (N, 6) float32."""
    values = np.asarray(commands, dtype=np.int64)
    index = np.where(values < 0, RoadOption.LANEFOLLOW.value, values) - 1  # VOID → LANEFOLLOW, value - 1
    if index.size and (index.min() < 0 or index.max() >= NUM_COMMANDS):
        bad = values[(index < 0) | (index >= NUM_COMMANDS)][0]
        raise ValueError(f"command {int(bad)} is not a RoadOption value")
    one_hot = torch.zeros((len(index), NUM_COMMANDS), dtype=torch.float32)
    one_hot[torch.arange(len(index)), torch.from_numpy(index)] = 1.0
    return one_hot


def collate_frames(items: Sequence[FrameItem] | FrameItem) -> FrameItem:
    """Stack items into a batch; optional fields that are None stay None (torch's default collate refuses).

    A batch already read by :meth:`FrameDataset.__getitems__` (a FrameItem) is returned as it is.
    """
    if isinstance(items, FrameItem):
        return items
    stacked: dict[str, Any] = {}
    for name in FrameItem._fields:
        values = [getattr(item, name) for item in items]
        stacked[name] = None if values[0] is None else torch.stack(values)
    return FrameItem(**stacked)


def clean_label_frames(episode: Episode) -> np.ndarray:
    """(N,) bool: frames of a recovery-data episode whose labels are the expert's own driving: not recorded
    under a steer offset, and no offset within the frames its future waypoints are taken from (2 s)."""
    perturbed = np.asarray(episode.array("perturbed")).astype(bool)
    horizon = FUTURE_STEPS * future_stride(float(episode.metadata.frame_rate_hz))
    # frame i is dirty when any of perturbed[i .. i + horizon] is set: a running count over that window
    counts = np.concatenate([[0], np.cumsum(perturbed)])
    upper = np.minimum(np.arange(len(perturbed)) + horizon + 1, len(perturbed))
    dirty = counts[upper] - counts[np.arange(len(perturbed))] > 0
    return ~dirty


class FrameDataset(Dataset[FrameItem]):
    """Every frame of every finished episode under ``root``, in episode-id order, memory-mapped.

    ``optional``: the optional expert targets to return (e.g. ``EXPERT_TARGETS`` for TCP); an episode that
    lacks one raises :class:`MissingFieldError` naming its ``episode.json`` at construction.
    ``full_future_only``: skip the last frames whose 4 future labels would run past the episode end (TCP).
    ``augment``: applied to the uint8 (H, W, 3) image before normalisation (e.g. colour jitter, training).
    """

    def __init__(
        self,
        root: str | Path,
        optional: Iterable[str] = (),
        normalisation: Normalisation | None = None,
        augment: Callable[[np.ndarray], np.ndarray] | None = None,
        full_future_only: bool = True,
        semantic_size: tuple[int, int] = (32, 32),
    ) -> None:
        self.optional = tuple(optional)
        self.semantic_size = tuple(semantic_size)
        for name in self.optional:
            if name not in OPTIONAL_ITEM_FIELDS:
                raise UnknownNameError("optional dataset field", name, OPTIONAL_ITEM_FIELDS)
        self.normalisation = normalisation or Normalisation()
        self.augment = augment
        self.episodes: list[Episode] = finished_episodes(root)
        items = [n for n in FrameItem._fields if n in _ITEM_FIELDS]
        items = [n for n in items if n not in OPTIONAL_ITEM_FIELDS or n in self.optional]
        needed = ("image", "command", *(_ITEM_FIELDS[n] for n in items))
        self._arrays: list[dict[str, np.ndarray]] = [
            {name: episode.array(name) for name in needed} for episode in self.episodes
        ]
        frames = []
        for i, (episode, arrays) in enumerate(zip(self.episodes, self._arrays, strict=True)):
            keep = np.arange(episode.num_frames)
            if full_future_only:
                keep = keep[np.asarray(episode.array("future_valid")) == 1]
            if "perturbed" in episode.fields:
                keep = keep[clean_label_frames(episode)[keep]]
            frames.append(np.stack([np.full_like(keep, i), keep], axis=1))
            if arrays["image"].shape[0] != episode.num_frames:
                raise DatasetError(f"{episode.path}: image.npy has {arrays['image'].shape[0]} frames")
        self._index = np.concatenate(frames) if frames else np.zeros((0, 2), dtype=np.int64)

    def __len__(self) -> int:
        return len(self._index)

    @property
    def frame_index(self) -> np.ndarray:
        """(len, 2) int: (episode position in ``episodes``, frame within the episode) of each item."""
        return self._index

    def field_values(self, name: str, rows: np.ndarray) -> np.ndarray:
        """The raw stored values of field ``name`` (e.g. ``"speed"``, ``"action"``) for dataset rows."""
        picked = self._index[np.asarray(rows, dtype=np.int64)]
        first = self.episodes[0].array(name) if self.episodes else np.zeros(0)
        out = np.empty((len(picked), *first.shape[1:]), dtype=first.dtype)
        for episode in np.unique(picked[:, 0]):
            where = np.flatnonzero(picked[:, 0] == episode)
            out[where] = np.asarray(self.episodes[int(episode)].array(name)[picked[where, 1]])
        return out

    def __getitems__(self, indices: Sequence[int]) -> FrameItem:
        """A whole batch at once (torch's DataLoader calls this when it exists): one gather per episode and
        field from the memory maps, one normalisation of the stacked images. Equal, value for value, to
        ``collate_frames([self[i] for i in indices])``; the image comes out channels-last in memory (the
        stored HWC bytes permuted, no copy), which is the layout the encoder runs fastest in."""
        if len(indices) == 0:
            raise IndexError("an empty batch")
        rows = np.asarray(indices, dtype=np.int64)
        if rows.min() < -len(self) or rows.max() >= len(self):
            raise IndexError(f"frame index out of range for a dataset of {len(self)} frames")
        picked = self._index[rows]
        names = self._arrays[0].keys()
        gathered: dict[str, np.ndarray] = {}
        for episode in np.unique(picked[:, 0]):
            where = np.flatnonzero(picked[:, 0] == episode)
            frames = picked[where, 1]
            arrays = self._arrays[int(episode)]
            for name in names:
                if name == "semantic":  # only the cell centres: 1/16 of the class map's bytes
                    chunk = np.asarray(arrays[name][(frames, *self._cell_slices(arrays[name].shape))])
                else:
                    chunk = np.asarray(arrays[name][frames])
                if name not in gathered:
                    gathered[name] = np.empty((len(rows), *chunk.shape[1:]), dtype=chunk.dtype)
                gathered[name][where] = chunk
        images = gathered.pop("image")
        if self.augment is not None:
            images = np.stack([self.augment(np.array(image)) for image in images])
        values: dict[str, Any] = {
            "image": self.normalisation.batch(images),
            "command": command_one_hot_batch(gathered.pop("command")),
        }
        if "semantic" in gathered:
            values["semantic"] = torch.from_numpy(gathered.pop("semantic").astype(np.int64))
        for name, field_name in _ITEM_FIELDS.items():
            if field_name in gathered:
                values[name] = torch.from_numpy(
                    np.ascontiguousarray(gathered[field_name], dtype=FIELDS[field_name].dtype)
                )
        return FrameItem(**values)

    def _cell_slices(self, shape: tuple[int, ...]) -> tuple[slice, slice]:
        """The rows and columns of an (..., H, W) class map at the centre pixel of each semantic cell."""
        height, width = shape[-2:]
        sy, sx = height // self.semantic_size[0], width // self.semantic_size[1]
        return slice(sy // 2, None, sy), slice(sx // 2, None, sx)

    def _cells(self, semantic: np.ndarray) -> np.ndarray:
        """(..., H, W) class map → (..., h, w) int64: the class at the centre pixel of each cell."""
        rows, cols = self._cell_slices(semantic.shape)
        return np.ascontiguousarray(semantic[..., rows, cols], dtype=np.int64)

    def __getitem__(self, index: int) -> FrameItem:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for a dataset of {len(self)} frames")
        episode, frame = (int(v) for v in self._index[index])
        arrays = self._arrays[episode]
        image = np.array(arrays["image"][frame])  # a copy: the memmap is read-only
        if self.augment is not None:
            image = self.augment(image)
        values: dict[str, Any] = {
            "image": self.normalisation(image),
            "command": command_one_hot(int(arrays["command"][frame])),
        }
        for name, field_name in _ITEM_FIELDS.items():
            if field_name in arrays:
                values[name] = torch.from_numpy(
                    np.array(arrays[field_name][frame], dtype=FIELDS[field_name].dtype)
                )
        if "semantic" in arrays:
            values["semantic"] = torch.from_numpy(self._cells(np.asarray(arrays["semantic"][frame])))
        return FrameItem(**values)
