"""The TCP/DTCP student as an Agent: a checkpoint loaded strictly, both branches decoded, fused into one
control (specs/tcp_dtcp.md §4).

Per step, from the sensors a student may use (``image``, ``speed``, ``command``, ``target_point``):

1. the network predicts 4 waypoints and the control branch's Beta(α, β) of (acc, steer);
2. the control branch's action is the decoded Beta (:func:`~.controllers.decode_beta`), mapped to
   (throttle, brake, steer); the trajectory branch's control comes from the waypoint PID controllers;
3. :class:`~.controllers.SituationFusion` mixes the two (``mode = "fusion"``, TCP's agent), or one branch
   is used alone (``mode = "control"`` / ``"trajectory"``, for ablations).

TCP's agent returns zero control on its first tick; so does this one (``warmup_steps``).

After every ``act`` the agent's :attr:`debug` holds what interpretability needs: the image it saw, the
layer-4 feature map (C, H', W'), the control branch's attention maps, both branches' steer and the fused
control. Agent spec: ``agents/tcp.toml`` / ``agents/dtcp.toml``; ``kwargs`` are ``mode``, ``device``,
``warmup_steps``, ``blind``, ``batch_width``, ``bf16``, ``traced`` and any
:class:`~.controllers.ControllerConfig` field under ``[kwargs.controller]``.

``blind = true`` is the camera ablation: the same network and controllers, with every image replaced by the
normalisation mean (an all-zero input tensor), so the drive shows what speed, command and target point alone
are worth; the study reports it beside each method.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from dtcp_bench.data.dataset import Normalisation, command_one_hot_batch
from dtcp_bench.errors import ConfigError
from dtcp_bench.models.checkpoint import load_checkpoint
from dtcp_bench.models.tcp import TCP, TCPOutputs
from dtcp_bench.policy.controllers import (
    ControllerConfig,
    CreepRule,
    SituationFusion,
    WaypointController,
    action_to_control,
    decode_beta,
)

MODES = ("fusion", "control", "trajectory")


class _Slot:
    """The per-episode state of one of the agent's lanes (its controllers' histories, step count)."""

    def __init__(self, config: ControllerConfig) -> None:
        self.waypoint_controller = WaypointController(config)
        self.fusion = SituationFusion(config)
        self.creep = CreepRule(config)
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.waypoint_controller.reset()
        self.fusion.reset()
        self.creep.reset()
        self.debug: dict[str, Any] = {}


class _DriveForward(nn.Module):
    """TCP's forward as the agent runs it: ``future=False`` and, with ``bf16``, under bfloat16 autocast with
    the outputs back in float32. Every output but the semantic logits (None without the future steps), as a
    tuple, so that it can be traced."""

    def __init__(self, model: TCP, device_type: str, bf16: bool) -> None:
        super().__init__()
        self.model = model
        self.device_type = device_type
        self.bf16 = bf16

    def forward(
        self, image: torch.Tensor, speed: torch.Tensor, target: torch.Tensor, command: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        with torch.autocast(self.device_type, dtype=torch.bfloat16, enabled=self.bf16):
            out = self.model(image, speed, target, command, future=False)
        fields = tuple(out)[: len(TCPOutputs._fields) - 1]  # semantic (last) is None without future steps
        return tuple(t.float() for t in fields) if self.bf16 else fields


def trace_drive_forward(forward: _DriveForward, example: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule:
    """``forward`` as a frozen TorchScript graph for inputs shaped like ``example``: the same kernels in the
    same order, so the same outputs bit for bit (``optimize_numerics=False`` keeps batch norm unfolded),
    without the Python of ~140 module calls per pass (1.25-1.5x faster on a 2-core CPU at 4-8 rows).

    torch 2.13 (the locked release) warns that TorchScript is deprecated in favour of ``torch.compile``,
    which on this model took 16 s per process with a warm cache, gained 1.18x and changed the outputs in the
    last bits; the agent's ``traced = false`` is the way out should a release drop ``torch.jit``."""
    with torch.inference_mode(), warnings.catch_warnings():
        # TCP.forward's feature-map size check reads a shape: a constant here, as every call has these shapes
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", r"`torch\.jit\.\w+` is deprecated", DeprecationWarning)
        graph = torch.jit.trace(forward.eval(), example, check_trace=False)
        return torch.jit.freeze(graph, optimize_numerics=False)


class TCPAgent:
    """A trained TCP or DTCP checkpoint driving from the camera (see the module docstring).

    ``batch_width`` > 1 lets one agent drive that many episodes at once (:meth:`act_batch`, which the
    evaluator's lockstep workers call: one batched forward pass per step for all of them). Every forward pass
    then runs on exactly ``batch_width`` rows, the unused ones zero: on this CPU a row's outputs are bit for
    bit the same whatever the other rows hold and wherever it sits, but not across batch sizes, so a fixed
    width keeps a route's drive independent of which routes share the batch, of the number of workers and
    of :meth:`act` (one episode, padded) versus :meth:`act_batch`. It is part of the agent spec, so results of
    two widths are never mixed.

    ``traced`` (default): the forward pass runs as a TorchScript graph traced once at load for that width
    (:func:`trace_drive_forward`); its outputs are bit for bit those of the eager module (a test checks it),
    so it is a speed setting only. ``traced = false`` runs the module eagerly. The graph holds a frozen
    copy of the weights and runs no module hooks: changing ``self.model`` after load, or hooking it, takes
    ``traced = false``.
    """

    privileged = False

    def __init__(
        self,
        checkpoint: str | Path,
        mode: Literal["fusion", "control", "trajectory"] = "fusion",
        device: str = "cpu",
        warmup_steps: int = 1,
        controller: dict[str, Any] | None = None,
        threads: int | None = 1,
        blind: bool = False,
        batch_width: int = 1,
        bf16: bool = False,
        traced: bool = True,
    ) -> None:
        if mode not in MODES:
            raise ConfigError(None, "kwargs.mode", f"one of {list(MODES)}", mode)
        for key, flag in (("blind", blind), ("bf16", bf16), ("traced", traced)):
            if not isinstance(flag, bool):
                raise ConfigError(None, f"kwargs.{key}", "true or false", flag)
        if not isinstance(batch_width, int) or isinstance(batch_width, bool) or batch_width < 1:
            raise ConfigError(None, "kwargs.batch_width", "an integer >= 1", batch_width)
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.checkpoint = Path(checkpoint)
        self.mode = mode
        self.device = torch.device(device)
        self.warmup_steps = int(warmup_steps)
        self.model, payload = load_checkpoint(self.checkpoint, self.device)
        self.train_config: dict[str, Any] = dict(payload.get("train_config", {}))
        self.model_kind = str(self.train_config.get("model", "tcp"))
        self.controller_config = ControllerConfig.from_dict(dict(controller or {}), "kwargs.controller")
        self.normalise = Normalisation()
        self.blind = blind
        self.bf16 = bf16  # bfloat16 autocast of the forward pass (fast on CPUs with AMX; numbers differ)
        self.batch_width = batch_width
        self.slots = [_Slot(self.controller_config) for _ in range(batch_width)]
        self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # as it trained
        self.traced = traced
        self._forward: nn.Module | torch.jit.ScriptModule = _DriveForward(self.model, self.device.type, bf16)
        if traced:
            self._forward = trace_drive_forward(self._forward, self._inputs([]))
        self.reset()

    # slot 0 is the one act() drives; these keep the single-episode attributes working
    @property
    def debug(self) -> dict[str, Any]:
        return self.slots[0].debug

    @property
    def waypoint_controller(self) -> WaypointController:
        return self.slots[0].waypoint_controller

    @property
    def fusion(self) -> SituationFusion:
        return self.slots[0].fusion

    def reset(self, seed: int | None = None) -> None:
        self.reset_slot(0, seed)

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """Start a new episode in lane ``slot`` (0 <= slot < batch_width)."""
        self.slots[slot].reset()

    @torch.inference_mode()
    def predict(self, obs: dict[str, Any]) -> Any:
        """The network's outputs for one observation (row 0 of a ``batch_width`` batch)."""
        return self.predict_batch([obs])

    @torch.inference_mode()
    def predict_batch(self, observations: Sequence[dict[str, Any]]) -> TCPOutputs:
        """The network's outputs (a :class:`~dtcp_bench.models.TCPOutputs`, no future steps) of
        ``batch_width`` rows: one per observation, then zero rows up to the width."""
        if not 1 <= len(observations) <= self.batch_width:
            raise ValueError(
                f"{len(observations)} observations for an agent of batch_width {self.batch_width}"
            )
        return TCPOutputs(*self._forward(*self._inputs(observations)))

    def _inputs(self, observations: Sequence[dict[str, Any]]) -> tuple[torch.Tensor, ...]:
        """The forward pass's (image, speed, target point, command) tensors of ``batch_width`` rows, on the
        agent's device: one row per observation, the rest zero (LANEFOLLOW)."""
        expected = tuple(self.model.config.image_size)
        width = self.batch_width
        images = np.zeros((width, *expected, 3), dtype=np.uint8)
        speeds = np.zeros(width, dtype=np.float32)
        targets = np.zeros((width, 2), dtype=np.float32)
        commands = np.full(width, 4, dtype=np.int64)  # LANEFOLLOW in the unused rows
        for row, obs in enumerate(observations):
            image = np.asarray(obs["image"], dtype=np.uint8)
            if image.shape[:2] != expected:
                raise ConfigError(
                    self.checkpoint,
                    "image",
                    f"camera images of {expected} (H, W) as trained",
                    image.shape[:2],
                )
            images[row] = image
            speeds[row] = float(np.asarray(obs["speed"], dtype=np.float64).reshape(-1)[0])
            targets[row] = np.asarray(obs["target_point"], dtype=np.float32).reshape(2)
            commands[row] = int(obs["command"])
        pixels = self.normalise.batch(images)
        if self.blind:  # the ablation: every pixel at the normalisation mean, i.e. zero input
            pixels = torch.zeros_like(pixels)
        return (
            pixels.to(self.device),
            torch.from_numpy(speeds).to(self.device),
            torch.from_numpy(targets).to(self.device),
            command_one_hot_batch(commands).to(self.device),
        )

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        return self.act_batch([obs], [0])[0]

    def act_batch(self, observations: Sequence[dict[str, Any]], slots: Sequence[int]) -> list[np.ndarray]:
        """One control per observation, observation i being the next step of the episode in lane
        ``slots[i]``; one forward pass for all of them."""
        if len(observations) != len(slots) or len(set(slots)) != len(slots):
            raise ValueError(
                f"observations {len(observations)} and distinct slots {list(slots)} must pair up"
            )
        out = self.predict_batch(observations)
        alpha, beta = out.alpha.cpu().numpy(), out.beta.cpu().numpy()
        all_waypoints = out.waypoints.cpu().numpy()
        controls = []
        for row, (obs, slot_index) in enumerate(zip(observations, slots, strict=True)):
            slot = self.slots[slot_index]
            speed = float(np.asarray(obs["speed"], dtype=np.float64).reshape(-1)[0])
            action = decode_beta(alpha[row], beta[row])
            ctrl = action_to_control(action)
            waypoints = all_waypoints[row]
            traj, traj_info = slot.waypoint_controller.control(waypoints, obs["target_point"], speed)
            turning = slot.fusion.turning
            if self.mode == "fusion":
                control = slot.fusion.fuse(ctrl, traj)
            else:
                control = ctrl if self.mode == "control" else traj
                slot.fusion.fuse(ctrl, traj)  # keeps the turning detector's history comparable across modes
            control, creeping = slot.creep.apply(control, speed)
            if slot.steps < self.warmup_steps:
                control = np.zeros(3)
            slot.steps += 1
            slot.debug = {
                "image": np.asarray(obs["image"]),
                "feature_map": out.feature_map[row].cpu().numpy(),
                "attention": out.attention[row].cpu().numpy(),
                "waypoints": waypoints,
                "action_ctrl": action,
                "control_ctrl": ctrl,
                "control_traj": traj,
                "steer_ctrl": float(ctrl[2]),
                "steer_traj": float(traj[2]),
                "turning": turning,
                "creeping": creeping,
                "control": control,
                **{f"traj_{k}": v for k, v in traj_info.items()},
            }
            controls.append(np.asarray(control, dtype=np.float32))
        return controls
