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
``warmup_steps``, ``blind`` and any :class:`~.controllers.ControllerConfig` field under
``[kwargs.controller]``.

``blind = true`` is the camera ablation: the same network and controllers, with every image replaced by the
normalisation mean (an all-zero input tensor), so the drive shows what speed, command and target point alone
are worth; the study reports it beside each method.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from dtcp_bench.data.dataset import Normalisation, command_one_hot
from dtcp_bench.errors import ConfigError
from dtcp_bench.models.checkpoint import load_checkpoint
from dtcp_bench.policy.controllers import (
    ControllerConfig,
    CreepRule,
    SituationFusion,
    WaypointController,
    action_to_control,
    decode_beta,
)

MODES = ("fusion", "control", "trajectory")


class TCPAgent:
    """A trained TCP or DTCP checkpoint driving from the camera (see the module docstring)."""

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
    ) -> None:
        if mode not in MODES:
            raise ConfigError(None, "kwargs.mode", f"one of {list(MODES)}", mode)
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
        self.waypoint_controller = WaypointController(self.controller_config)
        self.fusion = SituationFusion(self.controller_config)
        self.creep = CreepRule(self.controller_config)
        self.normalise = Normalisation()
        if not isinstance(blind, bool):
            raise ConfigError(None, "kwargs.blind", "true or false", blind)
        self.blind = blind
        self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # as it trained
        self.debug: dict[str, Any] = {}
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.steps = 0
        self.waypoint_controller.reset()
        self.fusion.reset()
        self.creep.reset()
        self.debug = {}

    @torch.inference_mode()
    def predict(self, obs: dict[str, Any]) -> Any:
        """The network's outputs (a :class:`~dtcp_bench.models.TCPOutputs` of batch 1) for one observation."""
        image = np.asarray(obs["image"], dtype=np.uint8)
        expected = tuple(self.model.config.image_size)
        if image.shape[:2] != expected:
            raise ConfigError(
                self.checkpoint, "image", f"camera images of {expected} (H, W) as trained", image.shape[:2]
            )
        speed = float(np.asarray(obs["speed"], dtype=np.float64).reshape(-1)[0])
        pixels = self.normalise(image)[None]
        if self.blind:  # the ablation: every pixel at the normalisation mean, i.e. zero input
            pixels = torch.zeros_like(pixels)
        return self.model(
            pixels.to(self.device).contiguous(memory_format=torch.channels_last),
            torch.tensor([speed], dtype=torch.float32, device=self.device),
            torch.as_tensor(np.asarray(obs["target_point"], dtype=np.float32)[None], device=self.device),
            command_one_hot(int(obs["command"]))[None].to(self.device),
            future=False,  # the future control steps only train; driving uses step 0
        )

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        out = self.predict(obs)
        speed = float(np.asarray(obs["speed"], dtype=np.float64).reshape(-1)[0])
        action = decode_beta(out.alpha[0].cpu().numpy(), out.beta[0].cpu().numpy())
        ctrl = action_to_control(action)
        waypoints = out.waypoints[0].cpu().numpy()
        traj, traj_info = self.waypoint_controller.control(waypoints, obs["target_point"], speed)
        turning = self.fusion.turning
        if self.mode == "fusion":
            control = self.fusion.fuse(ctrl, traj)
        else:
            control = ctrl if self.mode == "control" else traj
            self.fusion.fuse(ctrl, traj)  # keeps the turning detector's history comparable across modes
        control, creeping = self.creep.apply(control, speed)
        if self.steps < self.warmup_steps:
            control = np.zeros(3)
        self.steps += 1
        self.debug = {
            "image": np.asarray(obs["image"]),
            "feature_map": out.feature_map[0].cpu().numpy(),
            "attention": out.attention[0].cpu().numpy(),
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
        return np.asarray(control, dtype=np.float32)
