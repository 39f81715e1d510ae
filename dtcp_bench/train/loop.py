"""The training loop of TCP and DTCP (spec ``tcp_dtcp.md`` §2): Adam, StepLR, one ``compute_losses``.

Each epoch re-seeds every RNG from (seed, epoch), so a run resumed from its last checkpoint after a kill ends
with the same weights as one that never stopped. Checkpoints: ``checkpoints/last.pt`` (resume point) and the
top-k by validation loss as ``checkpoints/epoch_NNN.pt``, listed in ``checkpoints/index.json``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from dtcp_bench.data.dataset import EXPERT_TARGETS, FrameDataset, FrameItem, collate_frames
from dtcp_bench.data.writer import Episode, finished_episodes
from dtcp_bench.errors import ConfigError, DtcpBenchError, UnknownNameError
from dtcp_bench.models import MODEL_KINDS, TCP, LossWeights, ModelKind, TCPConfig, compute_losses
from dtcp_bench.models.checkpoint import (
    CheckpointError,
    load_state_strict,
    model_config_from_dict,
    model_config_to_dict,
    read_checkpoint,
    save_atomic,
    versions,
)

log = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoints"
LAST_CHECKPOINT = "last.pt"
INDEX_FILE = "index.json"
TENSORBOARD_DIR = "tensorboard"
# train-config keys that may change between a run and its resumption (training for longer, other hardware)
RESUMABLE_CHANGES = frozenset({"epochs", "num_workers", "device"})


class TrainingError(DtcpBenchError):
    """Training cannot go on (or start) as configured."""


class NonFiniteLossError(TrainingError):
    """A loss became NaN or infinite; training stopped and the last good checkpoint was kept."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Defaults are TCP's (spec §2) except the epoch count, which is CPU-sized."""

    data: Path = Path("data/rule_based_train")  # dataset root (data/NAME)
    model: ModelKind = "dtcp"  # "tcp" or "dtcp" (= TCP + the feature diversity loss)
    seed: int = 0  # model init, episode split, shuffling, dropout
    epochs: int = 60  # TCP trains 60 epochs
    batch_size: int = 32  # frames per step (TCP: 32 per GPU)
    lr: float = 1e-4  # Adam learning rate
    weight_decay: float = 1e-7  # Adam weight decay
    schedule: Literal["step", "none"] = "step"  # StepLR (TCP) or a constant learning rate
    lr_step_epochs: int = 30  # [epochs] StepLR step size
    lr_gamma: float = 0.5  # StepLR factor per step
    val_fraction: float = 0.1  # share of episodes held out for validation (whole episodes, at least 1)
    num_workers: int = 0  # DataLoader worker processes
    device: str = "auto"  # "auto" (CUDA when present), "cpu", "cuda", "cuda:1", ...
    amp: bool = False  # float16 autocast + GradScaler, CUDA only
    keep_top_k: int = 3  # checkpoints kept by validation loss
    diversity_weight: float | None = None  # λ_div of DTCP; None: the preset's 5e-5 (the λ_div sweep sets it)
    network: TCPConfig = field(default_factory=TCPConfig)  # sizes of the network

    def __post_init__(self) -> None:
        if self.model not in MODEL_KINDS:
            raise UnknownNameError("model", self.model, MODEL_KINDS)
        if self.schedule not in ("step", "none"):
            raise ConfigError(None, "schedule", "'step' or 'none'", self.schedule)
        for name in ("epochs", "batch_size", "lr_step_epochs", "keep_top_k"):
            if getattr(self, name) < 1:
                raise ConfigError(None, name, "a positive integer", getattr(self, name))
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
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise CheckpointError(path, f"train_config has unknown keys {unknown}")
        values = dict(data)
        values["data"] = Path(values["data"])
        values["network"] = model_config_from_dict(values["network"], path)
        return cls(**values)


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


def _forward(model: TCP, batch: FrameItem) -> Any:
    return model(batch.image, batch.speed, batch.target_point, batch.command)


def _check_finite(terms: dict[str, torch.Tensor], where: str, last_good: Path) -> None:
    bad = {name: float(v.detach()) for name, v in terms.items() if not math.isfinite(float(v.detach()))}
    if bad:
        raise NonFiniteLossError(
            f"non-finite loss at {where}: {bad}; training stopped. "
            f"Last good checkpoint: {_last_good(last_good)}"
        )


def _last_good(path: Path) -> str:
    return str(path) if path.is_file() else "none (no epoch finished)"


class _Run:
    """The state of one run between epochs; owns the files under ``out``."""

    def __init__(self, config: TrainConfig, out: Path) -> None:
        self.config, self.out = config, out
        self.ckpt_dir = out / CHECKPOINT_DIR
        self.last_path = self.ckpt_dir / LAST_CHECKPOINT
        self.device = resolve_device(config.device)
        self.use_amp = config.amp and self.device.type == "cuda"
        self.weights = LossWeights.for_model(config.model)
        if config.diversity_weight is not None:
            self.weights = replace(self.weights, diversity=config.diversity_weight)

        dataset = self._dataset(config.data)
        ids = [ep.episode_id for ep in dataset.episodes]
        train_ids, val_ids = split_episodes(ids, config.val_fraction, config.seed)
        self.split = {"train": train_ids, "val": val_ids}
        self.train_set = self._subset(dataset, set(train_ids))
        self.val_set = self._subset(dataset, set(val_ids))
        if len(self.train_set) == 0:
            raise TrainingError(f"{config.data}: no training frames (episodes {train_ids})")

        _seed_everything(config.seed)
        self.model = TCP(config.network).to(self.device)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay
        )
        self.scheduler: torch.optim.lr_scheduler.LRScheduler | None = (
            torch.optim.lr_scheduler.StepLR(
                self.optimizer, step_size=config.lr_step_epochs, gamma=config.lr_gamma
            )
            if config.schedule == "step"
            else None
        )
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.use_amp)
        self.epoch = 0  # epochs finished
        self.top: list[dict[str, Any]] = []  # [{"epoch", "val_loss", "file"}], best first
        self.step = 0

    @staticmethod
    def _dataset(root: Path) -> FrameDataset:
        episodes: list[Episode] = finished_episodes(root)
        if not episodes:
            raise TrainingError(f"{root}: no finished episodes to train on")
        optional = [f for f in EXPERT_TARGETS if all(f in ep.fields for ep in episodes)]
        missing = sorted(set(EXPERT_TARGETS) - set(optional))
        if missing:
            log.warning("%s: not every episode has %s; those loss terms are off", root, ", ".join(missing))
        return FrameDataset(root, optional=optional)

    @staticmethod
    def _subset(dataset: FrameDataset, episode_ids: set[str]) -> Subset[FrameItem]:
        keep = {i for i, ep in enumerate(dataset.episodes) if ep.episode_id in episode_ids}
        indices = [i for i, (episode, _) in enumerate(dataset._index) if int(episode) in keep]
        return Subset(dataset, indices)

    # -- checkpoints --------------------------------------------------------------------------------
    def _payload(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "model_config": model_config_to_dict(self.config.network),
            "train_config": self.config.to_dict(),
            "versions": versions(),
            "epoch": self.epoch,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": None if self.scheduler is None else self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "state": {"top": self.top, "step": self.step, "split": self.split},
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
            if self.scheduler is not None:
                self.scheduler.load_state_dict(payload["scheduler"])
            self.scaler.load_state_dict(payload["scaler"])
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(self.last_path, f"optimiser state does not fit: {exc}") from None
        self.epoch = int(payload["epoch"])
        self.top = list(payload["state"]["top"])
        self.step = int(payload["state"]["step"])
        log.info("resumed %s at epoch %d", self.last_path, self.epoch)
        return True

    def save(self, val_loss: float) -> None:
        """Write this epoch's checkpoint if it is top-k, then ``last.pt``, then prune and index."""
        name = f"epoch_{self.epoch:03d}.pt"
        entry = {"epoch": self.epoch, "val_loss": val_loss, "file": name}
        ranked = sorted([*self.top, entry], key=lambda e: (e["val_loss"], e["epoch"]))
        self.top = ranked[: self.config.keep_top_k]
        payload = self._payload()
        if entry in self.top:
            save_atomic(payload, self.ckpt_dir / name)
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
            "epochs_done": self.epoch,
            "metric": "val_loss (mean 'total' of compute_losses over the validation frames)",
        }
        tmp = self.ckpt_dir / f".{INDEX_FILE}.tmp"
        tmp.write_text(json.dumps(index, indent=2) + "\n")
        os.replace(tmp, self.ckpt_dir / INDEX_FILE)

    # -- epochs -------------------------------------------------------------------------------------
    def _loader(self, subset: Subset[FrameItem], shuffle: bool, seed: int) -> DataLoader[FrameItem]:
        generator = torch.Generator()
        generator.manual_seed(seed)
        return DataLoader(
            subset,
            batch_size=self.config.batch_size,
            shuffle=shuffle,
            num_workers=self.config.num_workers,
            collate_fn=collate_frames,
            generator=generator,
            worker_init_fn=_worker_init,
            pin_memory=self.device.type == "cuda",
        )

    def _losses(self, batch: FrameItem, where: str) -> dict[str, torch.Tensor]:
        with torch.autocast(self.device.type, dtype=torch.float16, enabled=self.use_amp):
            outputs = _forward(self.model, batch)
        outputs = type(outputs)(*(v.float() for v in outputs))
        bad = [name for name, v in outputs._asdict().items() if not bool(torch.isfinite(v).all())]
        if bad:  # Beta(NaN) would raise a bare ValueError inside compute_losses
            raise NonFiniteLossError(
                f"non-finite loss at {where}: the network outputs {', '.join(bad)} are NaN/inf; training "
                f"stopped. Last good checkpoint: {_last_good(self.last_path)}"
            )
        return compute_losses(outputs, batch, self.weights, speed_scale=self.config.network.speed_scale)

    def train_epoch(self, writer: SummaryWriter) -> None:
        epoch = self.epoch + 1
        seed = _epoch_seed(self.config.seed, epoch)
        _seed_everything(seed)
        self.model.train()
        loader = self._loader(self.train_set, shuffle=True, seed=seed)
        bar = tqdm(loader, desc=f"epoch {epoch}/{self.config.epochs}", leave=False, disable=None)
        for batch in bar:
            batch = _to_device(batch, self.device)
            where = f"epoch {epoch}, step {self.step}"
            terms = self._losses(batch, where)
            _check_finite(terms, where, self.last_path)
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(terms["total"]).backward()
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.step += 1
            for name, value in terms.items():
                writer.add_scalar(f"train/{name}", float(value.detach()), self.step)
            bar.set_postfix(loss=f"{float(terms['total'].detach()):.4f}")
        writer.add_scalar("train/lr", self.optimizer.param_groups[0]["lr"], epoch)
        if self.scheduler is not None:
            self.scheduler.step()

    @torch.no_grad()
    def validate(self, writer: SummaryWriter) -> float:
        """Frame-weighted mean of every term of ``compute_losses`` over the validation (else train) set."""
        epoch = self.epoch + 1
        subset = self.val_set if len(self.val_set) else self.train_set
        self.model.eval()
        sums: dict[str, float] = {}
        count = 0
        for batch in self._loader(subset, shuffle=False, seed=0):
            batch = _to_device(batch, self.device)
            terms = self._losses(batch, f"validation of epoch {epoch}")
            size = batch.image.shape[0]
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + float(value) * size
            count += size
        means = {name: total / count for name, total in sums.items()}
        _check_finite(
            {k: torch.tensor(v) for k, v in means.items()}, f"validation of epoch {epoch}", self.last_path
        )
        for name, mean in means.items():
            writer.add_scalar(f"val/{name}", mean, epoch)
        return means["total"]


def train(config: TrainConfig, out: str | Path) -> Path:
    """Train ``config.model`` on ``config.data`` into ``out``; resumes from ``out/checkpoints/last.pt``.

    Returns the best checkpoint by validation loss. Raises :class:`NonFiniteLossError` on a NaN/inf loss,
    leaving the last good checkpoint in place.
    """
    out = Path(out)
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
                    run.train_epoch(writer)
                    val_loss = run.validate(writer)
                    run.epoch += 1
                    run.save(val_loss)
                    log.info("epoch %d/%d: val_loss %.5f", run.epoch, config.epochs, val_loss)
    if not run.top:
        raise TrainingError(f"{out}: no checkpoint was written")
    return run.ckpt_dir / run.top[0]["file"]
