"""``RoachAgent``: a trained Roach checkpoint driving through the Agent protocol, exposing what TCP distils.

Privileged (``obs["privileged"]`` with the BEV: spec ``privileged = true``, ``bev = true``). It builds the 6-d
measurements itself from the privileged ego state and its own previous control, acts deterministically
with the Beta mode (Roach; ``action = "mode"``) or mean (``action = "mean"``, a spec kwarg), and keeps the
step's distillation targets in :attr:`RoachAgent.last_outputs`.

The mode of a nearly flat Beta is a poor point estimate: at α = 1.0001, β = 1.04 the density is flat within
4 % but its mode is 0, a full brake, where its mean is 0.49 (coasting). The shipped clone's acceleration
Beta is that flat at nearly every standstill (README, "At a standstill the clone does not know whether to
go"). For a sharp Beta the two agree: Beta(500, 10) has mode 0.982 and mean 0.980. On `lav` the mean drove
worse than the mode (README), so the mode stays the default.

Loading is strict: the file must be an SB3 zip written by this package's trainer (``roach_meta`` of format
``dtcp-roach-v1`` and a ``BetaActorCriticPolicy``); the policy is rebuilt from the checkpoint's own spaces and
kwargs and its weights loaded with ``strict=True``, onto the given device.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtcp_bench.errors import ConfigError, DtcpBenchError
from dtcp_bench.experts.roach.control import acc_steer_to_control, bev_input, measurements

ACTION_POINTS = ("mode", "mean")  # the Beta's point the agent acts with


class CheckpointError(DtcpBenchError):
    """A file that is not a Roach policy checkpoint (or does not fit the observations it is given)."""


@dataclass(frozen=True)
class RoachOutputs:
    """One step's outputs: the targets TCP distils (protocol.md §3.11)."""

    action: np.ndarray  # (2,) (acc, steer) ∈ [-1, 1]², the Beta mode (or mean: RoachAgent's ``action``)
    control: np.ndarray  # (3,) (throttle, brake, steer) sent to the world
    alpha: np.ndarray  # (2,) Beta α of (acc, steer)  (TCP's "action_mu")
    beta: np.ndarray  # (2,) Beta β of (acc, steer)   (TCP's "action_sigma")
    value: float  # value head
    feature: np.ndarray  # (256,) shared trunk output
    speed: float  # [m/s] ego speed
    measurements: np.ndarray  # (6,) the policy's measurement input


def load_policy(checkpoint: str | Path, device: str = "cpu") -> tuple[Any, dict[str, Any]]:
    """(BetaActorCriticPolicy in eval mode, roach_meta) from a checkpoint; CheckpointError otherwise."""
    from stable_baselines3.common.save_util import load_from_zip_file

    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy

    path = Path(checkpoint)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such Roach checkpoint file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a Roach policy checkpoint (not an SB3 zip archive)")
    try:
        data, params, _ = load_from_zip_file(path, device=device, print_system_info=False)
    except Exception as exc:
        raise CheckpointError(
            f"{path}: not a Roach policy checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    data = data or {}
    meta = data.get("roach_meta")
    policy_class = data.get("policy_class")
    if not isinstance(meta, dict) or meta.get("format") != "dtcp-roach-v1":
        raise CheckpointError(
            f"{path}: not a Roach policy checkpoint (no roach_meta of format dtcp-roach-v1)"
        )
    if policy_class is not BetaActorCriticPolicy:
        raise CheckpointError(f"{path}: not a Roach policy checkpoint (policy class {policy_class!r})")
    if not params or "policy" not in params:
        raise CheckpointError(f"{path}: not a Roach policy checkpoint (no policy weights)")
    policy = BetaActorCriticPolicy(
        observation_space=data["observation_space"],
        action_space=data["action_space"],
        lr_schedule=lambda _: 0.0,
        **data.get("policy_kwargs", {}),
    )
    try:
        policy.load_state_dict(params["policy"], strict=True)  # type: ignore[arg-type]
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: Roach policy weights do not match its own config: {exc}") from None
    policy.to(device)
    policy.set_training_mode(False)
    return policy, meta


class RoachAgent:
    """A Roach checkpoint as an Agent (see the module docstring)."""

    privileged = True
    needs_bev = True

    def __init__(self, checkpoint: str | Path, device: str = "cpu", action: str = "mode") -> None:
        import torch

        if action not in ACTION_POINTS:
            raise ConfigError(None, "kwargs.action", f"one of {list(ACTION_POINTS)}", action)
        self.action_point = action
        self.checkpoint = Path(checkpoint)
        self.device = device
        self.policy, self.meta = load_policy(self.checkpoint, device)
        self._bev_shape = tuple(self.policy.observation_space["bev"].shape)
        self._torch = torch
        self._bev_config = self.meta["config"]["env"]["env_config"].get("bev", "the default")
        self._obstacle_channel = bool(self.meta["config"]["env"].get("obstacle_channel", False))
        self.last_outputs: RoachOutputs | None = None
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self._last_control = np.zeros(3, dtype=np.float32)
        self.last_outputs = None

    def explain(self, obs: dict[str, Any]) -> RoachOutputs:
        """The policy's outputs for ``obs`` without changing the agent's state."""
        priv = obs.get("privileged") if isinstance(obs, dict) else None
        if priv is None or priv.get("bev") is None:
            raise ValueError(
                "RoachAgent is privileged and needs the BEV: "
                "obs['privileged'] = env.unwrapped.privileged(bev=True) "
                "(agent spec: privileged = true, bev = true)"
            )
        bev = bev_input(priv, self._obstacle_channel)
        if bev.shape != self._bev_shape:
            raise CheckpointError(
                f"{self.checkpoint}: trained on BEVs of shape {self._bev_shape}, got {bev.shape}; "
                f"evaluate with the env's bev config {self._bev_config}"
            )
        meas = measurements(priv, self._last_control)
        th = self._torch
        with th.no_grad():
            tensors = {
                "bev": th.as_tensor(bev[None], device=self.device),
                "measurements": th.as_tensor(meas[None], device=self.device),
            }
            out = self.policy.explain(tensors)
        if self.action_point == "mean":
            alpha, beta = out["alpha"][0].double(), out["beta"][0].double()
            point = (2.0 * alpha / (alpha + beta) - 1.0).cpu().numpy()
        else:
            point = out["action"][0].cpu().numpy()
        action = np.clip(point.astype(np.float32), -1.0, 1.0)
        return RoachOutputs(
            action=action,
            control=acc_steer_to_control(action),
            alpha=out["alpha"][0].cpu().numpy(),
            beta=out["beta"][0].cpu().numpy(),
            value=float(out["value"][0]),
            feature=out["feature"][0].cpu().numpy(),
            speed=float(priv["ego"]["speed"]),
            measurements=meas,
        )

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        outputs = self.explain(obs)
        self.last_outputs = outputs
        self._last_control = outputs.control
        return outputs.control.copy()
