"""The training loop of TCP and DTCP (spec ``tcp_dtcp.md`` §2): Adam, StepLR, one ``compute_losses``.

Each epoch re-seeds every RNG from (seed, epoch), so a run resumed from its last checkpoint after a kill ends
with the same weights as one that never stopped. Checkpoints: ``checkpoints/last.pt`` (resume point) and the
top-k by validation loss as ``checkpoints/epoch_NNN.pt``, listed in ``checkpoints/index.json``.
"""

from __future__ import annotations

import json
import logging
import math
import random
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset, WeightedRandomSampler
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from dtcp_bench.config import CONFIG, FolderPath, Real, build, pydantic_dataclass
from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset, FrameItem, Normalisation, collate_frames
from dtcp_bench.data.writer import Episode, finished_episodes
from dtcp_bench.errors import ConfigError, DtcpBenchError, UnknownNameError
from dtcp_bench.fileio import atomic_write_text
from dtcp_bench.models import TCP, LossWeights, ModelKind, TCPConfig, TCPOutputs, compute_losses
from dtcp_bench.models.checkpoint import (
    CheckpointError,
    load_state_strict,
    model_config_to_dict,
    read_checkpoint,
    save_atomic,
    versions,
)
from dtcp_bench.models.config import model_config_values
from dtcp_bench.models.losses import actions_to_controls, decode_beta_actions, tcp_val_loss

log = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoints"
LAST_CHECKPOINT = "last.pt"
INDEX_FILE = "index.json"
TENSORBOARD_DIR = "tensorboard"
EVERY_DIR = "every"  # checkpoints/every/: learning-curve checkpoints (keep_every_epochs)
METRICS_FILE = "metrics.jsonl"  # one line per epoch: losses, validation, open-loop metrics
VAL_METRICS = {
    "loss": "val_loss (mean 'total' of compute_losses over the validation frames)",
    "tcp": "TCP's val_loss: waypoint L1 + L1(throttle) + 5 L1(steer) + L1(brake) of the control branch",
}
# train-config keys that may change between a run and its resumption (training for longer, other hardware)
RESUMABLE_CHANGES = frozenset({"epochs", "num_workers", "device"})


class TrainingError(DtcpBenchError):
    """Training cannot go on (or start) as configured."""


class NonFiniteLossError(TrainingError):
    """A loss became NaN or infinite; training stopped and the last good checkpoint was kept."""


@pydantic_dataclass(frozen=True, config=CONFIG)
class TrainConfig:
    """One training run. Defaults are TCP's (spec §2) except the epoch count, which is CPU-sized."""

    data: FolderPath = Path("data/rule_based_train")  # dataset root (data/NAME)
    model: ModelKind = "dtcp"  # "tcp" or "dtcp" (= TCP + the feature diversity loss)
    seed: int = 0  # model init, episode split, shuffling, dropout
    epochs: int = 60  # TCP trains 60 epochs
    batch_size: int = 32  # frames per step (TCP: 32 per GPU)
    lr: Real = 1e-4  # Adam learning rate
    weight_decay: Real = 1e-7  # Adam weight decay
    schedule: Literal["step", "none", "cosine"] = "step"  # StepLR (TCP), constant, or per-step cosine decay
    lr_step_epochs: int = 30  # [epochs] StepLR step size
    lr_gamma: Real = 0.5  # StepLR factor per step
    warmup_steps: int = 0  # [optimiser steps] linear warm-up from 0 to lr before the schedule (not in TCP)
    min_lr_factor: Real = 0.0  # [-] the cosine schedule ends at lr × this
    val_fraction: Real = 0.1  # share of episodes held out for validation (whole episodes, at least 1)
    val_metric: Literal["loss", "tcp"] = "loss"  # ranks the top-k: "loss" = mean total of compute_losses;
    # "tcp" = TCP's val_loss: waypoint L1 + L1(throttle) + 5·L1(steer) + L1(brake) of the control branch
    num_workers: int = 0  # DataLoader worker processes
    device: str = "auto"  # "auto" (CUDA when present), "cpu", "cuda", "cuda:1", ...
    amp: bool = False  # float16 autocast + GradScaler, CUDA only
    bf16: bool | Literal["auto"] = False  # bfloat16 autocast (weights and optimiser stay float32; not in
    # TCP); "auto": on where the device computes bfloat16 natively (native_bf16), float32 elsewhere
    keep_top_k: int = 3  # checkpoints kept by validation loss
    keep_every_epochs: int = 0  # also keep checkpoints/every/epoch_NNN.pt every this many epochs (0: none),
    # whatever their validation loss: the points of a learning curve
    diversity_weight: Real | None = None  # λ_div of DTCP; None: the preset's 5e-5 (the λ_div sweep sets it)
    semantic_weight: Real = 0.0  # auxiliary semantic loss (not in TCP): cross-entropy of the network's
    # semantic head against the camera's class map (the dataset needs --semantic; network.semantic_classes)
    reason_weights: dict[str, Real] = field(default_factory=dict)  # sampling weight of frames by what the
    # rule-based expert reacts to within the next 2 s (schema.EXPERT_REASONS, e.g. {"passing": 4}): rare
    # events (an obstacle to pass, a walker) seen more often; frames with no listed reason keep weight 1
    # --- which frames are trained on, and how often (none of these is in TCP; defaults change nothing)
    frame_stride: int = 1  # [frames] train on every n-th frame of each episode (consecutive 10 Hz frames
    # are near duplicates; TCP's data is 2 Hz)
    samples_per_epoch: int | None = None  # frames drawn per epoch, with replacement by weight; None: one
    # shuffled pass over the training frames (when every weight is 1)
    standstill_speed: Real = 0.1  # [m/s] a frame at or below this speed is a standstill frame
    standstill_weight: Real = 1.0  # sampling weight of standstill frames where the expert holds the brake
    restart_weight: Real = 1.0  # sampling weight of standstill frames where the expert moves off
    # (throttle > 0): the inertia problem is a model that learns "stopped means stay stopped"
    speed_input_noise: Real = 0.0  # [m/s] std of Gaussian noise on the speed fed to the network in training
    # --- photometric augmentation of the camera image, per frame (TCP: mild photometric, tcp_dtcp.md §2)
    augment_prob: Real = 0.0  # [-] probability of each transform below, drawn per frame
    augment_brightness: Real = 0.15  # [-] ± shift of the [0, 1] pixel values
    augment_contrast: Real = 0.25  # [-] contrast factor in 1 ± this
    augment_noise: Real = 0.03  # [-] std of additive Gaussian pixel noise on the [0, 1] scale
    network: TCPConfig = field(default_factory=TCPConfig)  # sizes of the network

    def __post_init__(self) -> None:  # types (model, schedule, val_metric included) are checked already
        for name in ("epochs", "batch_size", "lr_step_epochs", "keep_top_k", "frame_stride"):
            value = getattr(self, name)
            if value < 1:
                raise ConfigError(None, name, "a positive integer", value)
        for name in ("warmup_steps", "keep_every_epochs"):
            value = getattr(self, name)
            if value < 0:
                raise ConfigError(None, name, "an integer >= 0", value)
        if self.samples_per_epoch is not None and self.samples_per_epoch < 1:
            raise ConfigError(None, "samples_per_epoch", "a positive integer or None", self.samples_per_epoch)
        from dtcp_bench.data.schema import EXPERT_REASONS

        for reason, weight in self.reason_weights.items():
            if reason not in EXPERT_REASONS:
                raise UnknownNameError("expert reason", reason, EXPERT_REASONS, where="reason_weights")
            if not weight >= 0:  # NaN too
                raise ConfigError(None, f"reason_weights.{reason}", "a non-negative number", weight)
        for name in (
            "lr",
            "semantic_weight",
            "min_lr_factor",
            "standstill_speed",
            "standstill_weight",
            "restart_weight",
            "speed_input_noise",
            "augment_prob",
            "augment_brightness",
            "augment_contrast",
            "augment_noise",
        ):
            value = getattr(self, name)
            if not value >= 0.0:  # NaN too
                raise ConfigError(None, name, "a non-negative number", value)
        if self.augment_prob > 1.0:
            raise ConfigError(None, "augment_prob", "a probability in [0, 1]", self.augment_prob)
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(None, "val_fraction", "a fraction in [0, 1)", self.val_fraction)
        if self.num_workers < 0:
            raise ConfigError(None, "num_workers", "0 or more", self.num_workers)
        if self.diversity_weight is not None:
            if self.model != "dtcp":
                raise ConfigError(
                    None,
                    "diversity_weight",
                    "unset for --model tcp (TCP has no diversity loss)",
                    self.diversity_weight,
                )
            if not self.diversity_weight >= 0.0:
                raise ConfigError(None, "diversity_weight", "a non-negative number", self.diversity_weight)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["data"] = str(self.data)
        data["network"] = model_config_to_dict(self.network)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any], path: str | Path = "<in-memory>") -> TrainConfig:
        """The config a checkpoint recorded (``to_dict``); an unknown key or a wrong value is a
        CheckpointError naming the file and the key."""
        values = dict(data)
        if isinstance(values.get("data"), str):
            values["data"] = Path(values["data"])
        if isinstance(values.get("network"), dict):
            values["network"] = model_config_values(values["network"])  # errors: train_config.network.*
        try:
            return build(cls, values, "train_config")
        except ConfigError as exc:
            raise CheckpointError(path, f"train_config is invalid: {exc.detail}") from None


def split_episodes(episode_ids: Sequence[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """(train, val) episode ids: a seeded shuffle of the sorted ids; val: round(n·fraction), at least 1."""
    ids = sorted(episode_ids)
    random.Random(seed).shuffle(ids)
    n_val = 0 if val_fraction == 0 or len(ids) < 2 else max(1, round(len(ids) * val_fraction))
    n_val = min(n_val, len(ids) - 1)
    return sorted(ids[n_val:]), sorted(ids[:n_val])


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 natively: a CUDA GPU that supports it, or a CPU with AMX or
    AVX512-BF16. Elsewhere (an AVX2-only CPU, e.g.) bfloat16 is emulated: the study's training step ran 12x
    slower in bfloat16 than in float32 on an AVX2 AMD EPYC, and 1.4x faster on a CPU with AMX."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # torch.cpu's own, private in 2.13
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)


def resolve_bf16(setting: bool | str, device: torch.device) -> bool:
    """``TrainConfig.bf16`` on ``device``: True or False as given, "auto" by :func:`native_bf16`."""
    return native_bf16(device) if setting == "auto" else bool(setting)


def _precision(bf16: bool) -> str:
    return "bfloat16" if bf16 else "float32"


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _worker_init(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)


@contextmanager
def _deterministic(enabled: bool) -> Iterator[None]:
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(enabled or previous)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous)


def _to_device(batch: FrameItem, device: torch.device) -> FrameItem:
    moved: dict[str, Any] = {
        k: None if v is None else v.to(device, non_blocking=True) for k, v in batch._asdict().items()
    }
    return FrameItem(**moved)


def _check_finite(terms: dict[str, torch.Tensor], where: str, last_good: Path) -> None:
    bad = {name: float(v.detach()) for name, v in terms.items() if not math.isfinite(float(v.detach()))}
    if bad:
        raise NonFiniteLossError(
            f"non-finite loss at {where}: {bad}; training stopped. "
            f"Last good checkpoint: {_last_good(last_good)}"
        )


def _last_good(path: Path) -> str:
    return str(path) if path.is_file() else "none (no epoch finished)"


def frame_weights(dataset: FrameDataset, rows: np.ndarray, config: TrainConfig) -> np.ndarray:
    """Sampling weight of each frame (rows into ``dataset``): 1, except standstill frames, which get
    ``standstill_weight`` when the expert holds the brake and ``restart_weight`` when it moves off; times the
    largest ``reason_weights`` entry among the expert's reasons in this frame and the next 2 s (so a
    manoeuvre is weighted from where its future waypoints start to show it)."""
    speed = dataset.field_values("speed", rows)
    action = dataset.field_values("action", rows)  # (throttle, brake, steer)
    still = speed <= config.standstill_speed
    weights = np.ones(len(rows), dtype=np.float64)
    weights[still & (action[:, 0] <= 0.0)] = config.standstill_weight
    weights[still & (action[:, 0] > 0.0)] = config.restart_weight
    if config.reason_weights:
        weights *= _reason_weights(dataset, rows, config.reason_weights)
    return weights


def _reason_weights(dataset: FrameDataset, rows: np.ndarray, table: dict[str, float]) -> np.ndarray:
    from dtcp_bench.data.schema import EXPERT_REASONS, FUTURE_STEPS, future_stride

    by_code = np.ones(len(EXPERT_REASONS), dtype=np.float64)
    for reason, weight in table.items():
        by_code[EXPERT_REASONS.index(reason)] = weight
    picked = dataset.frame_index[rows]
    out = np.ones(len(rows), dtype=np.float64)
    for position in np.unique(picked[:, 0]):
        episode = dataset.episodes[int(position)]
        if "expert_reason" not in episode.fields:
            raise TrainingError(
                f"{episode.path}: reason_weights need the expert's reasons (expert_reason), which this "
                "episode lacks (its expert does not expose them)"
            )
        per_frame = by_code[np.asarray(episode.array("expert_reason"), dtype=np.int64)]
        horizon = FUTURE_STEPS * future_stride(float(episode.metadata.frame_rate_hz))
        padded = np.concatenate([per_frame, np.ones(horizon)])
        ahead = np.lib.stride_tricks.sliding_window_view(padded, horizon + 1).max(axis=1)
        where = np.flatnonzero(picked[:, 0] == position)
        out[where] = ahead[picked[where, 1]]
    return out


class PhotometricAugment:
    """TCP-style mild photometric augmentation of a normalised (B, 3, H, W) batch, per frame and transform
    with probability ``prob``: a brightness shift, a contrast change around the frame's per-channel mean and
    additive Gaussian noise, all on the [0, 1] pixel scale, then clipped back to the valid pixel range. Draws
    from torch's global generator (seeded per epoch by the loop), so a run is reproducible."""

    def __init__(self, config: TrainConfig, normalisation: Normalisation) -> None:
        self.prob = config.augment_prob
        self.brightness, self.contrast, self.noise = (
            config.augment_brightness,
            config.augment_contrast,
            config.augment_noise,
        )
        self.std = torch.tensor(normalisation.std).view(1, 3, 1, 1)
        mean = torch.tensor(normalisation.mean).view(1, 3, 1, 1)
        self.low, self.high = (0.0 - mean) / self.std, (1.0 - mean) / self.std

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """The augmented batch; only the frames some transform fires on are touched (in place).

        Brightness and contrast together are one affine map per frame and channel, ``x·f + (c·(1 − f) + b)``
        with ``c`` the frame's channel mean (the contrast is taken around the brightened frame's mean,
        ``c + b``, which gives the same map); the noise is drawn only for the frames it fires on."""
        if self.prob <= 0:
            return images
        batch = images.shape[0]
        draws = torch.rand(batch, 5)  # fires of brightness, contrast, noise; then the two amounts
        fire = draws[:, :3] < self.prob
        chosen = torch.nonzero(fire.any(dim=1)).flatten()
        if len(chosen) == 0:
            return images
        device = images.device
        std, low, high = (t.to(device) for t in (self.std, self.low, self.high))
        fire, draws = fire[chosen].to(device), draws[chosen].to(device)
        index = chosen.to(device)
        frames = images[index]
        n = len(chosen)
        shift = (fire[:, 0] * (draws[:, 3] * 2 - 1) * self.brightness).view(n, 1, 1, 1) / std
        factor = (1.0 + (draws[:, 4] * 2 - 1) * self.contrast * fire[:, 1]).view(n, 1, 1, 1)
        centre = frames.mean(dim=(2, 3), keepdim=True)
        frames.mul_(factor).add_(centre * (1.0 - factor) + shift)
        noisy = torch.nonzero(fire[:, 2]).flatten()
        if len(noisy):
            shape = (len(noisy), *frames.shape[1:])
            noise = torch.randn(shape, dtype=frames.dtype).to(device)
            frames[noisy] += noise * (self.noise / std)
        images[index] = torch.clamp(frames, low, high)
        return images


class _Run:
    """The state of one run between epochs; owns the files under ``out``."""

    def __init__(self, config: TrainConfig, out: Path) -> None:
        self.config, self.out = config, out
        self.ckpt_dir = out / CHECKPOINT_DIR
        self.last_path = self.ckpt_dir / LAST_CHECKPOINT
        self.device = resolve_device(config.device)
        self.use_amp = config.amp and self.device.type == "cuda"
        self.bf16 = resolve_bf16(config.bf16, self.device)  # a resumed run keeps its own (resume)
        self.weights = LossWeights.for_model(config.model)
        if config.diversity_weight is not None:
            self.weights = replace(self.weights, diversity=config.diversity_weight)

        if config.semantic_weight > 0 and not config.network.semantic_classes:
            raise ConfigError(
                None, "semantic_weight", "0 unless network.semantic_classes > 0", config.semantic_weight
            )
        if config.semantic_weight > 0:
            self.weights = replace(self.weights, semantic=config.semantic_weight)
        semantic_size = tuple(config.network.semantic_size) if self.weights.semantic > 0 else None
        self.dataset = dataset = self._dataset(config.data, semantic_size)  # type: ignore[arg-type]
        ids = [ep.episode_id for ep in dataset.episodes]
        train_ids, val_ids = split_episodes(ids, config.val_fraction, config.seed)
        self.split = {"train": train_ids, "val": val_ids}
        self.train_rows = self._rows(dataset, set(train_ids), config.frame_stride)
        self.val_rows = self._rows(dataset, set(val_ids), config.frame_stride)
        if len(self.train_rows) == 0:
            raise TrainingError(f"{config.data}: no training frames (episodes {train_ids})")
        self.train_set: Subset[FrameItem] = Subset(dataset, self.train_rows.tolist())
        self.val_set: Subset[FrameItem] = Subset(dataset, self.val_rows.tolist())
        self.sample_weights = frame_weights(dataset, self.train_rows, config)
        uniform = bool(np.all(self.sample_weights == 1.0))
        self.resample = config.samples_per_epoch is not None or not uniform
        samples = config.samples_per_epoch or (
            len(self.train_rows) if uniform else max(1, round(float(self.sample_weights.sum())))
        )
        self.samples_per_epoch = int(samples)
        self.steps_per_epoch = math.ceil(self.samples_per_epoch / config.batch_size)
        self.total_steps = self.steps_per_epoch * config.epochs
        self.augment = PhotometricAugment(config, dataset.normalisation)

        _seed_everything(config.seed)
        self.model = TCP(config.network).to(self.device)
        self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # fastest for the encoder
        self.optimizer = torch.optim.Adam(  # fused: one pass over the weights, 5x faster on the CPU
            self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=True
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self.lr_factor)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.use_amp)
        self.epoch = 0  # epochs finished
        self.top: list[dict[str, Any]] = []  # [{"epoch", "val_loss", "file"}], best first
        self.step = 0

    def lr_factor(self, step: int) -> float:
        """The learning rate of optimiser step ``step`` (0-based) as a factor of ``lr``: the schedule, after a
        linear warm-up of ``warmup_steps``. "step" is TCP's StepLR (× ``lr_gamma`` every ``lr_step_epochs``
        epochs), "cosine" decays to ``min_lr_factor`` over the whole run, "none" is constant."""
        c = self.config
        warmup = min(1.0, (step + 1) / c.warmup_steps) if c.warmup_steps else 1.0
        if c.schedule == "step":
            return warmup * c.lr_gamma ** ((step // self.steps_per_epoch) // c.lr_step_epochs)
        if c.schedule == "cosine":
            span = max(1, self.total_steps - c.warmup_steps)
            progress = min(1.0, max(0, step - c.warmup_steps) / span)
            return warmup * (
                c.min_lr_factor + (1 - c.min_lr_factor) * 0.5 * (1 + math.cos(math.pi * progress))
            )
        return warmup

    @staticmethod
    def _dataset(root: Path, semantic_size: tuple[int, int] | None = None) -> FrameDataset:
        episodes: list[Episode] = finished_episodes(root)
        if not episodes:
            raise TrainingError(f"{root}: no finished episodes to train on")
        optional = [f for f in EXPERT_TARGETS if all(f in ep.fields for ep in episodes)]
        missing = sorted(set(EXPERT_TARGETS) - set(optional))
        if missing:
            log.warning("%s: not every episode has %s; those loss terms are off", root, ", ".join(missing))
        if all("expert_reason" in ep.fields for ep in episodes):
            optional.append("reason")
        if semantic_size is not None:
            if not all("semantic" in ep.fields for ep in episodes):
                raise TrainingError(
                    f"{root}: the semantic loss needs the camera's class map in every episode "
                    "(collect with --semantic), or set the loss weight semantic_weight = 0"
                )
            optional.append("semantic")
        return FrameDataset(root, optional=optional, semantic_size=semantic_size or (32, 32))

    @staticmethod
    def _rows(dataset: FrameDataset, episode_ids: set[str], stride: int) -> np.ndarray:
        """Dataset rows of the frames of ``episode_ids`` whose frame index is a multiple of ``stride``."""
        keep = np.array([ep.episode_id in episode_ids for ep in dataset.episodes], dtype=bool)
        index = dataset.frame_index
        if len(index) == 0:
            return np.zeros(0, dtype=np.int64)
        chosen = keep[index[:, 0]] & (index[:, 1] % stride == 0)
        return np.flatnonzero(chosen).astype(np.int64)

    # -- checkpoints --------------------------------------------------------------------------------
    def _payload(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "model_config": model_config_to_dict(self.config.network),
            "train_config": self.config.to_dict(),
            "versions": versions(),
            "epoch": self.epoch,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "state": {"top": self.top, "step": self.step, "split": self.split, "bf16": self.bf16},
        }

    def resume(self) -> bool:
        """Load ``last.pt`` when present (its train config must match); True when resumed."""
        if not self.last_path.exists():
            return False
        payload = read_checkpoint(self.last_path, map_location=self.device)
        saved = TrainConfig.from_dict(payload["train_config"], self.last_path).to_dict()
        current = self.config.to_dict()
        changed = sorted(k for k in current if k not in RESUMABLE_CHANGES and current[k] != saved[k])
        if changed:
            raise CheckpointError(
                self.last_path,
                f"its run was trained with other settings ({', '.join(changed)}: "
                f"{[saved[k] for k in changed]} vs {[current[k] for k in changed]}); use another --out",
            )
        load_state_strict(self.model, payload["model"], self.last_path)
        try:
            self.optimizer.load_state_dict(payload["optimizer"])
            self.scheduler.load_state_dict(payload["scheduler"])
            self.scaler.load_state_dict(payload["scaler"])
        except (ValueError, KeyError, RuntimeError, TypeError) as exc:
            raise CheckpointError(self.last_path, f"optimiser state does not fit: {exc}") from None
        self.epoch = int(payload["epoch"])
        self.top = list(payload["state"]["top"])
        self.step = int(payload["state"]["step"])
        saved_bf16 = payload["state"].get("bf16")  # None: a run from before "auto" (its bf16 was a bool)
        if saved_bf16 is not None and saved_bf16 != self.bf16:
            log.warning(
                "%s: the run trained in %s and goes on in it (bf16 = %s would choose %s on this device)",
                self.last_path,
                _precision(saved_bf16),
                self.config.bf16,
                _precision(self.bf16),
            )
            self.bf16 = saved_bf16
        log.info("resumed %s at epoch %d", self.last_path, self.epoch)
        return True

    def save(self, val_loss: float) -> None:
        """Write this epoch's checkpoint if it is top-k (or a learning-curve point), then ``last.pt``, then
        prune and index."""
        name = f"epoch_{self.epoch:03d}.pt"
        entry = {"epoch": self.epoch, "val_loss": val_loss, "file": name}
        ranked = sorted([*self.top, entry], key=lambda e: (e["val_loss"], e["epoch"]))
        self.top = ranked[: self.config.keep_top_k]
        payload = self._payload()
        if entry in self.top:
            save_atomic(payload, self.ckpt_dir / name)
        every = self.config.keep_every_epochs
        if every and self.epoch % every == 0:
            save_atomic(payload, self.ckpt_dir / EVERY_DIR / name)
        save_atomic(payload, self.last_path)
        self.prune_and_index()

    def prune_and_index(self) -> None:
        kept = {e["file"] for e in self.top}
        for path in self.ckpt_dir.glob("epoch_*.pt"):
            if path.name not in kept:
                path.unlink()
        index = {
            "top": self.top,
            "best": self.top[0]["file"] if self.top else None,
            "last": LAST_CHECKPOINT,
            "every": sorted(p.name for p in (self.ckpt_dir / EVERY_DIR).glob("epoch_*.pt")),
            "epochs_done": self.epoch,
            "steps_done": self.step,
            "samples_seen": self.step * self.config.batch_size,
            "metric": VAL_METRICS[self.config.val_metric],
        }
        atomic_write_text(self.ckpt_dir / INDEX_FILE, json.dumps(index, indent=2) + "\n")

    # -- epochs -------------------------------------------------------------------------------------
    def _loader(self, subset: Subset[FrameItem], shuffle: bool, seed: int) -> DataLoader[FrameItem]:
        generator = torch.Generator()
        generator.manual_seed(seed)
        sampler = None
        if shuffle and self.resample:
            sampler = WeightedRandomSampler(
                self.sample_weights.tolist(), self.samples_per_epoch, replacement=True, generator=generator
            )
        return DataLoader(
            subset,
            batch_size=self.config.batch_size,
            shuffle=shuffle and sampler is None,
            sampler=sampler,
            num_workers=self.config.num_workers,
            collate_fn=collate_frames,
            generator=generator,
            worker_init_fn=_worker_init,
            pin_memory=self.device.type == "cuda",
        )

    def _outputs(self, batch: FrameItem, training: bool) -> TCPOutputs:
        speed = batch.speed
        if training and self.config.speed_input_noise > 0:
            noise = torch.randn(speed.shape, dtype=speed.dtype).to(speed.device)
            speed = (speed + noise * self.config.speed_input_noise).clamp_min(0.0)
        image = self.augment(batch.image) if training else batch.image
        with (
            torch.autocast(self.device.type, dtype=torch.float16, enabled=self.use_amp),
            torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16),
        ):
            outputs = self.model(image, speed, batch.target_point, batch.command)
        return type(outputs)(*(None if v is None else v.float() for v in outputs))

    def _losses(self, outputs: TCPOutputs, batch: FrameItem, where: str) -> dict[str, torch.Tensor]:
        # one sum per output, checked at once: a NaN or inf anywhere makes its sum non-finite (isfinite on
        # every element cost 5 % of a training step); a float32 sum of finite activations overflows only
        # past ~1e38 / their count, far beyond anything a network that trains produces
        present = {name: v for name, v in outputs._asdict().items() if v is not None}
        sums = torch.stack([v.detach().sum() for v in present.values()])
        ok = torch.isfinite(sums).tolist()
        bad = [name for name, finite in zip(present, ok, strict=True) if not finite]
        if bad:  # Beta(NaN) would raise a bare ValueError inside compute_losses
            raise NonFiniteLossError(
                f"non-finite loss at {where}: the network outputs {', '.join(bad)} are NaN/inf; training "
                f"stopped. Last good checkpoint: {_last_good(self.last_path)}"
            )
        return compute_losses(outputs, batch, self.weights, speed_scale=self.config.network.speed_scale)

    def train_epoch(self, writer: SummaryWriter) -> dict[str, float]:
        """One epoch; returns the frame-weighted mean of each loss term over it."""
        epoch = self.epoch + 1
        seed = _epoch_seed(self.config.seed, epoch)
        _seed_everything(seed)
        self.model.train()
        loader = self._loader(self.train_set, shuffle=True, seed=seed)
        bar = tqdm(loader, desc=f"epoch {epoch}/{self.config.epochs}", leave=False, disable=None)
        sums: dict[str, float] = {}
        count = 0
        for batch in bar:
            batch = _to_device(batch, self.device)
            where = f"epoch {epoch}, step {self.step}"
            terms = self._losses(self._outputs(batch, training=True), batch, where)
            _check_finite(terms, where, self.last_path)
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(terms["total"]).backward()
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.scheduler.step()
            self.step += 1
            size = batch.image.shape[0]
            for name, value in terms.items():
                scalar = float(value.detach())
                writer.add_scalar(f"train/{name}", scalar, self.step)
                sums[name] = sums.get(name, 0.0) + scalar * size
            count += size
            bar.set_postfix(loss=f"{float(terms['total'].detach()):.4f}")
        writer.add_scalar("train/lr", self.optimizer.param_groups[0]["lr"], self.step)
        return {name: total / max(count, 1) for name, total in sums.items()}

    @torch.no_grad()
    def validate(self, writer: SummaryWriter) -> tuple[float, dict[str, Any]]:
        """(ranking metric, every validation figure): the frame-weighted mean of each term of
        ``compute_losses`` and the open-loop metrics (:func:`open_loop_metrics`) over the validation (else
        train) set. The ranking metric is ``val_metric``'s."""
        epoch = self.epoch + 1
        subset = self.val_set if len(self.val_set) else self.train_set
        self.model.eval()
        sums: dict[str, float] = {}
        count = 0
        collected: dict[str, list[torch.Tensor]] = {}
        for batch in self._loader(subset, shuffle=False, seed=0):
            batch = _to_device(batch, self.device)
            outputs = self._outputs(batch, training=False)
            terms = self._losses(outputs, batch, f"validation of epoch {epoch}")
            size = batch.image.shape[0]
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + float(value) * size
            count += size
            for name, value in per_frame_outputs(outputs, batch).items():
                collected.setdefault(name, []).append(value.cpu())
        means = {name: total / count for name, total in sums.items()}
        frames = {name: torch.cat(values).numpy() for name, values in collected.items()}
        means["tcp_val_loss"] = float(frames["tcp_val_loss"].mean())
        _check_finite(
            {k: torch.tensor(v) for k, v in means.items()}, f"validation of epoch {epoch}", self.last_path
        )
        for name, mean in means.items():
            writer.add_scalar(f"val/{name}", mean, epoch)
        open_loop = open_loop_metrics(frames)
        for name, value in open_loop.items():
            if value is not None:
                writer.add_scalar(f"open_loop/{name}", value, epoch)
        metric = means["tcp_val_loss"] if self.config.val_metric == "tcp" else means["total"]
        return metric, {"val": means, "open_loop": open_loop, "val_frames": count}


def per_frame_outputs(outputs: TCPOutputs, batch: FrameItem) -> dict[str, torch.Tensor]:
    """What :func:`open_loop_metrics` needs of each validation frame (predictions and expert labels)."""
    controls = actions_to_controls(decode_beta_actions(outputs.alpha, outputs.beta))
    out = {
        "tcp_val_loss": tcp_val_loss(outputs, batch),
        "waypoint_l1": (outputs.waypoints - batch.future_waypoints).abs().mean(dim=(1, 2)),
        "control": controls,
        "expert": batch.action,
        "speed": batch.speed,
        "waypoints": outputs.waypoints,
    }
    if batch.reason is not None:
        out["reason"] = batch.reason.to(torch.int64)
    return out


def open_loop_metrics(frames: dict[str, np.ndarray], brake_threshold: float = 0.1) -> dict[str, Any]:
    """Open-loop figures of held-out frames, from :func:`per_frame_outputs` stacked over the set:

    - ``waypoint_l1`` [m]: mean L1 of the 4 predicted waypoints;
    - ``throttle_l1``, ``brake_l1``, ``steer_l1``: the decoded control branch against the expert's control;
    - ``brake_recall``: of the frames where the expert brakes (brake > ``brake_threshold``), the share where
      the control branch brakes too, and ``brake_precision`` the other way round; ``brake_recall_<reason>``
      per binding reason of the rule-based expert (red light, pedestrian, ...), where the dataset has them;
    - ``go_recall``: of standstill frames (speed ≤ 0.1 m/s) where the expert moves off, the share where the
      control branch gives throttle (the inertia failure shows here first);
    - ``waypoint_l1_passing``, ``waypoint_l1_obstacle``: the waypoint L1 on frames where the expert passes
      (or stops for) a static obstacle.
    """
    from dtcp_bench.data.schema import EXPERT_REASONS

    control, expert = frames["control"], frames["expert"]

    def share(mask: np.ndarray, hit: np.ndarray) -> float | None:
        return float(hit[mask].mean()) if mask.any() else None

    expert_brakes = expert[:, 1] > brake_threshold
    student_brakes = control[:, 1] > brake_threshold
    restart = (frames["speed"] <= 0.1) & (expert[:, 0] > 0.0)
    out: dict[str, Any] = {
        "frames": len(expert),
        "waypoint_l1": float(frames["waypoint_l1"].mean()),
        "throttle_l1": float(np.abs(control[:, 0] - expert[:, 0]).mean()),
        "brake_l1": float(np.abs(control[:, 1] - expert[:, 1]).mean()),
        "steer_l1": float(np.abs(control[:, 2] - expert[:, 2]).mean()),
        "brake_recall": share(expert_brakes, student_brakes),
        "brake_precision": share(student_brakes, expert_brakes),
        "go_recall": share(restart, control[:, 0] > 0.0),
        "expert_brake_frames": int(expert_brakes.sum()),
    }
    if "reason" in frames:
        for code, name in enumerate(EXPERT_REASONS):
            mask = expert_brakes & (frames["reason"] == code)
            if mask.sum() >= 1:
                out[f"brake_recall_{name}"] = share(mask, student_brakes)
                out[f"brake_frames_{name}"] = int(mask.sum())
            if name in ("passing", "obstacle") and (frames["reason"] == code).any():
                # passing a static obstacle is a lateral manoeuvre: how well the waypoints follow it
                out[f"waypoint_l1_{name}"] = float(frames["waypoint_l1"][frames["reason"] == code].mean())
    return out


def _append_metrics(out: Path, row: dict[str, Any]) -> None:
    """One line per epoch in ``OUT/metrics.jsonl`` (the learning curve); a resumed run drops the lines of
    epochs after its checkpoint first, so the file always matches the weights."""
    path = out / METRICS_FILE
    rows = [r for r in read_metrics(out) if int(r.get("epoch", 0)) < int(row["epoch"])] + [row]
    atomic_write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of a run's ``metrics.jsonl`` (empty when it has none)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def train(config: TrainConfig, out: str | Path) -> Path:
    """Train ``config.model`` on ``config.data`` into ``out``; resumes from ``out/checkpoints/last.pt``.

    Returns the best checkpoint by validation loss. Raises :class:`NonFiniteLossError` on a NaN/inf loss,
    leaving the last good checkpoint in place.
    """
    from dtcp_bench.data.verify import check_for_training

    out = Path(out)
    check_for_training(config.data)  # a damaged dataset is refused here, not minutes into an epoch
    run = _Run(config, out)
    deterministic = run.device.type == "cpu"
    with _deterministic(deterministic):
        run.resume()
        if run.epoch >= config.epochs:
            log.info("%s: already trained for %d epochs", out, run.epoch)
        else:
            out.mkdir(parents=True, exist_ok=True)
            (out / "train_config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
            with SummaryWriter(str(out / TENSORBOARD_DIR)) as writer:
                while run.epoch < config.epochs:
                    started = time.perf_counter()
                    train_terms = run.train_epoch(writer)
                    val_loss, figures = run.validate(writer)
                    run.epoch += 1
                    # the epoch's line first: a kill between the two leaves a line that the resumed run
                    # rewrites, where the other order lost it (the checkpoint said the epoch was done)
                    _append_metrics(
                        out,
                        {
                            "epoch": run.epoch,
                            "step": run.step,
                            "samples_seen": run.step * config.batch_size,
                            "lr": run.optimizer.param_groups[0]["lr"],
                            "precision": _precision(run.bf16),
                            "val_metric": val_loss,
                            "train": train_terms,
                            **figures,
                            "wallclock": {"epoch_s": round(time.perf_counter() - started, 2)},
                        },
                    )
                    run.save(val_loss)
                    log.info("epoch %d/%d: %s %.5f", run.epoch, config.epochs, config.val_metric, val_loss)
    if not run.top:
        raise TrainingError(f"{out}: no checkpoint was written")
    return run.ckpt_dir / run.top[0]["file"]
