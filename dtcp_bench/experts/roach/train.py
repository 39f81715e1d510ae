"""Training the Roach expert: SB3 PPO with the Beta policy on :class:`RoachEnv`, an optional behaviour-cloning
warm start from the rule-based expert, atomic periodic checkpoints and resume.

Parallelism on this 2-core machine (highway_env_probe.md §4): one process = DummyVecEnv with ``n_envs`` envs
and one torch thread. SubprocVecEnv is not faster here; use the second core for a second, independent run
(``dtcp-bench expert train --seed 2022 --out runs/roach_b &``): separate ``--out`` folders never collide.

Checkpoints: ``OUT/checkpoints/ckpt_<timesteps>.zip`` (SB3 zip, written to a temporary name and then
``os.replace``d), each carrying ``roach_meta``: the full config, the timestep counter, the numpy / torch /
python RNG states, each env's route generator state and package versions. ``--resume`` continues from the
newest one: same config required (``total_timesteps`` may grow); the interrupted episodes restart (SB3 does
not save env state), the timestep counter, optimiser and generators continue. The final model is
``OUT/roach_expert.zip`` with an agent spec ``OUT/roach_expert.toml`` next to it.

The behaviour-cloning warm start keeps its own progress in ``OUT/bc/`` (the demonstrations as memmaps, the
weights and a state file after every fit; see :func:`warm_start`): ``--resume`` during it continues after
the last finished fit. Once the warm start is checkpointed (``ckpt_000000000.zip``) the demonstrations are
deleted and ``OUT/bc/state.json`` stays as its record.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import random
import re
from dataclasses import field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dtcp_bench.config import CONFIG, Real, build, pydantic_dataclass
from dtcp_bench.errors import ConfigError, DtcpBenchError
from dtcp_bench.experts.roach.control import MEASUREMENT_SPEED_SCALE
from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig
from dtcp_bench.fileio import atomic_write_bytes, atomic_write_text, sha256_file

log = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_PATTERN = re.compile(r"^ckpt_(\d+)\.zip$")
FINAL_NAME = "roach_expert"
BC_DIR = "bc"  # the warm start's demonstrations and progress, until it is checkpointed
BC_STATE = "state.json"
META_KEY = "roach_meta"
ROACH_FORMAT = "dtcp-roach-v1"
AGENT_ENTRY_POINT = "dtcp_bench.experts.roach.agent:RoachAgent"
VALUE_PARAMETERS = ("mlp_extractor.value_net.", "value_net.")  # the critic's own layers in SB3's policy


@pydantic_dataclass(frozen=True, config=CONFIG)
class PPOConfig:
    """protocol.md §3.6, scaled for CPU where marked. SB3's KL early stop is Roach's (> 1.5 × target_kl)."""

    learning_rate: Real = 1e-4  # Roach 1e-5 with halving; 10x for short CPU runs (no schedule)
    n_steps: int = 1024  # [steps per env per update] Roach 12288 over 6 envs
    batch_size: int = 256  # Roach
    n_epochs: int = 10  # Roach up to 20; halved for CPU (the KL early stop usually ends sooner anyway)
    gamma: Real = 0.99  # Roach
    gae_lambda: Real = 0.9  # Roach
    clip_range: Real = 0.2  # Roach
    ent_coef: Real = 0.01  # Roach (constant)
    vf_coef: Real = 0.5  # Roach
    max_grad_norm: Real = 0.5  # Roach
    target_kl: Real = 0.01  # Roach
    adam_eps: Real = 1e-5  # Roach
    # [env steps] updates whose rollout began before this train the value head alone (actor and shared
    # encoder frozen), so a cloned actor is not updated against a critic that never saw its returns
    # (not in Roach, which trains from scratch)
    value_warmup_steps: int = 0
    # [-] × KL(policy ‖ suggestion) on the last 100 steps before a failure (Roach 0.05; .exploration)
    exploration_coef: Real = 0.0


@pydantic_dataclass(frozen=True, config=CONFIG)
class BCConfig:
    """Warm start: fit the policy's Beta log-likelihood (and the value) to rule-based expert driving."""

    steps: int = 5000  # [env steps] of demonstrations collected inside RoachEnv
    epochs: int = 8
    batch_size: int = 64  # small batches: more gradient steps per demonstration collected
    learning_rate: Real = 3e-4
    max_grad_norm: Real = 1.0
    action_margin: Real = (
        0.1  # targets clipped into ±(1 - margin): a Beta with α, β > 1 has zero density at ±1, and
        # near it the likelihood rewards ever larger α, β without bound
    )
    # L1 between the Beta's mode (the action the agent drives with) and the expert's action, added to the
    # likelihood: the likelihood alone, on labels that sit at both ends (full throttle / holding the brake),
    # settles on a flat Beta (α = β = 1) whose mode is meaningless
    mode_weight: Real = 1.0
    nll_weight: Real = 1.0  # × the negative log-likelihood
    value_weight: Real = 0.5  # × MSE(value, discounted return to go)
    # DAgger (Ross et al. 2011): after the first fit, ``dagger_rounds`` times drive ``dagger_steps`` steps
    # with the current policy (the expert's action with probability ``dagger_expert_share``), label each state
    # with the rule-based expert's action, add them to the demonstrations and fit again. Fixes the states
    # plain cloning never sees (recovering from its own drift).
    # Causal confusion (de Haan et al. 2019): the measurements carry the previous step's control, and a
    # cloned policy learns to repeat it (it never starts again after a stop). The cloning fit sees those
    # entries replaced by uniform noise over their ranges, so it must act from the BEV and the speed.
    randomise_previous_control: bool = True
    # braking is rare but decides every infraction: frames where the expert brakes get this share of the
    # total weight in the likelihood (0: the frames' own share)
    brake_share: Real = 0.0
    # the inertia problem (Codevilla et al. 2019): at a standstill the expert holds the brake for seconds
    # (lights, stop signs, traffic) and accelerates for one frame, so a clone learns "stopped: stay
    # stopped". Frames below standstill_speed where the expert accelerates get this share of the standstill
    # frames' weight (0: their own share), so the policy must read the BEV to decide when to go.
    standstill_go_share: Real = 0.5
    standstill_speed: Real = 0.5  # [m/s]
    dagger_rounds: int = 0
    dagger_steps: int = 5000  # [env steps] per round
    dagger_expert_share: Real = 0.2  # [-] probability of executing the expert's action


@pydantic_dataclass(frozen=True, config=CONFIG)
class TrainConfig:
    """One training run, complete: recorded in every checkpoint, compared on resume."""

    out: str = "runs/roach"  # output folder
    seed: int = 2021  # Roach's; env i draws its routes from seed · 1000 + i
    total_timesteps: int = 200_000  # [env steps]
    n_envs: int = 1  # DummyVecEnv
    checkpoint_every: int = 20_000  # [env steps]
    torch_threads: int = 1
    device: str = "cpu"
    progress_bar: bool = True
    env: RoachEnvConfig = field(default_factory=RoachEnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    bc: BCConfig | None = None  # None: PPO from scratch
    # start from this trained checkpoint's policy (e.g. more DAgger rounds on a warm start); its own record
    # is kept in this run's roach_meta as "parent"
    init_policy: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> TrainConfig:
        """Checked construction from JSON-like values (:func:`dtcp_bench.config.build`): ``env`` and
        ``ppo`` (absent or null: their defaults) and ``bc`` (null: none) are built from their tables, and a
        mistake is named by its dotted key (``ppo.n_step``)."""
        values = {**raw, "env": raw.get("env") or {}, "ppo": raw.get("ppo") or {}}
        return build(cls, values)


class TrainingError(DtcpBenchError):
    """A run cannot start or resume as asked (config mismatch, no checkpoint to resume from)."""


# ------------------------------------------------------------------------------------------------------------
# Checkpoints
# ------------------------------------------------------------------------------------------------------------


def policy_kwargs() -> dict[str, Any]:
    from torch import nn

    from dtcp_bench.experts.roach.models import FEATURE_DIM, RoachFeaturesExtractor

    return {
        "features_extractor_class": RoachFeaturesExtractor,
        "features_extractor_kwargs": {"features_dim": FEATURE_DIM},
        "net_arch": {"pi": [256, 256], "vf": [256, 256]},  # Roach's policy and value heads
        "activation_fn": nn.ReLU,
        "optimizer_kwargs": {"eps": PPOConfig().adam_eps},
    }


def latest_checkpoint(out: str | Path) -> Path | None:
    folder = Path(out) / CHECKPOINT_DIR
    found = [
        (int(m.group(1)), p) for p in folder.glob("ckpt_*.zip") if (m := CHECKPOINT_PATTERN.match(p.name))
    ]
    return max(found)[1] if found else None


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("dtcp-bench", "stable-baselines3", "torch", "gymnasium", "highway-env", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "unknown"
    return out


def _rng_states(envs: list[RoachEnv]) -> dict[str, Any]:
    import torch

    return {
        "numpy": _jsonable(np.random.get_state()),
        "python": _jsonable(random.getstate()),
        "torch": torch.get_rng_state().tolist(),
        "envs": [e.rng_state for e in envs],
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (tuple, list)):
        return [_jsonable(v) for v in x]
    return x


def _restore_rng(states: dict[str, Any], envs: list[RoachEnv]) -> None:
    import torch

    n = states["numpy"]
    np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), int(n[2]), int(n[3]), float(n[4])))
    p = states["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
    torch.set_rng_state(torch.tensor(states["torch"], dtype=torch.uint8))
    for env, s in zip(envs, states["envs"], strict=False):
        env.rng_state = s


def save_checkpoint(
    model: Any, path: Path, config: TrainConfig, envs: list[RoachEnv], extra: dict | None = None
) -> Path:
    """Write ``model`` (+ ``roach_meta``) to ``path`` atomically: saved into memory, then one fsynced write
    of a temporary sibling and ``os.replace`` (a kill never leaves a torn checkpoint)."""
    setattr(
        model,
        META_KEY,
        {
            "format": ROACH_FORMAT,
            "config": config.to_dict(),
            "num_timesteps": int(model.num_timesteps),
            "rng": _rng_states(envs),
            "versions": _versions(),
            **(extra or {}),
        },
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    model.save(buffer, include=[META_KEY])
    atomic_write_bytes(path, buffer.getvalue(), fsync=True)
    return path


def write_agent_spec(
    checkpoint: Path,
    name: str = "roach",
    description: str = "Roach-style PPO expert (BEV + measurements, Beta policy).",
    spec: Path | None = None,
) -> Path:
    """An agent spec for the evaluator and :func:`~.qualify.qualify`: next to the checkpoint, or at ``spec``
    (then naming the checkpoint by its path relative to the spec's folder, so a moved run still resolves)."""
    where = checkpoint.name if spec is None else os.path.relpath(checkpoint.resolve(), spec.resolve().parent)
    spec = checkpoint.with_suffix(".toml") if spec is None else spec
    spec.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        spec,
        f'name = "{name}"\n'
        f'entry_point = "{AGENT_ENTRY_POINT}"\n'
        f'checkpoint = "{where}"\n'
        "privileged = true\n"
        "bev = true\n"
        f'description = "{description}"\n',
    )
    return spec


def curve_points(
    run_dir: str | Path, every: int = 1, specs_dir: str | Path | None = None
) -> list[tuple[str, int, Path]]:
    """The policies of a run's learning curve as ``(name, PPO env steps, agent spec)``, by steps: the parent
    it started from (``init_policy`` as its checkpoints record it, at 0 steps, unless the run has its own
    ``ckpt_000000000``), the step-0 checkpoint, every ``every``-th later checkpoint (the last always) and
    the final policy (``roach_expert_<steps>``) unless its weights are the last checkpoint's. Specs are
    written to ``specs_dir`` (default ``RUN/curve/specs``) naming their checkpoint relative to themselves,
    never beside a checkpoint."""
    import torch

    from dtcp_bench.experts.roach.agent import load_policy

    if every < 1:
        raise ConfigError(None, "every", "an integer >= 1", every)
    run = Path(run_dir)
    specs = Path(specs_dir) if specs_dir is not None else run / "curve" / "specs"
    found = sorted(
        (int(m.group(1)), p)
        for p in (run / CHECKPOINT_DIR).glob("ckpt_*.zip")
        if (m := CHECKPOINT_PATTERN.match(p.name))
    )
    zero = [c for c in found if c[0] == 0]
    later = [c for c in found if c[0] > 0]
    chosen = zero + [c for i, c in enumerate(later) if (i + 1) % every == 0 or i == len(later) - 1]
    points: list[tuple[str, int, Path]] = [(p.stem, steps, p) for steps, p in chosen]
    final = run / f"{FINAL_NAME}.zip"
    if final.is_file():
        policy, meta = load_policy(final)
        last = load_policy(chosen[-1][1])[0].state_dict() if chosen else None
        same = last is not None and all(torch.equal(v, last[k]) for k, v in policy.state_dict().items())
        if not same:
            steps = int(meta.get("num_timesteps", 0))
            points.append((f"{FINAL_NAME}_{steps}", steps, final))
    if not points:
        raise TrainingError(
            f"{run}: no checkpoints ({CHECKPOINT_DIR}/ckpt_<steps>.zip) and no {FINAL_NAME}.zip"
        )
    if not zero:
        parent = _recorded_parent(run, points[0][2])
        if parent is not None:
            points.insert(0, ("parent", 0, parent))
    return [
        (name, steps, write_agent_spec(path, name=f"roach_{name}", spec=specs / f"{name}.toml"))
        for name, steps, path in sorted(points, key=lambda x: x[1])
    ]


def _recorded_parent(run: Path, checkpoint: Path) -> Path | None:
    """The ``init_policy`` a checkpoint records (``roach_meta["parent"]``): its path as recorded, else
    relative to the run folder; refused when the file's bytes are no longer the ones trained from."""
    from dtcp_bench.experts.roach.agent import load_policy

    record = load_policy(checkpoint)[1].get("parent")
    if not record:
        return None
    recorded = Path(record["checkpoint"])
    candidates = [recorded] if recorded.is_absolute() else [recorded, run / recorded, run.parent / recorded]
    for path in candidates:
        if path.is_file():
            if sha256_file(path) != record["sha256"]:
                raise TrainingError(
                    f"{checkpoint}: its parent {path} has changed since the run started from it (sha256 "
                    f"{sha256_file(path)[:12]}…, recorded {record['sha256'][:12]}…)"
                )
            return path
    raise TrainingError(
        f"{checkpoint}: its parent {recorded} is not found (tried {[str(c) for c in candidates]})"
    )


# ------------------------------------------------------------------------------------------------------------
# Behaviour cloning warm start
# ------------------------------------------------------------------------------------------------------------


def collect_demonstrations(
    env: RoachEnv,
    steps: int,
    gamma: float,
    policy: Any = None,
    expert_share: float = 1.0,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, np.ndarray]:
    """Drive ``steps`` steps inside ``env``: obs, the rule-based expert's (acc, steer), return to go.

    With ``policy`` (DAgger) the executed action is the policy's deterministic one, or the expert's with
    probability ``expert_share``; the label is always the expert's.
    """
    if env.config.desired_speed != "rule_based":
        raise ConfigError(
            None, "env.desired_speed", "'rule_based' for a BC warm start", env.config.desired_speed
        )
    rng = np.random.default_rng(seed)
    bevs, meas, acts, rewards, ends = [], [], [], [], []
    from tqdm.auto import tqdm

    obs, _ = env.reset()
    desc = "DAgger drive" if policy is not None else "BC demonstrations"
    for _ in tqdm(range(steps), desc=desc, unit="step", disable=not progress, leave=False):
        assert env.expert_action is not None
        label = env.expert_action.copy()
        bevs.append(obs["bev"])
        meas.append(obs["measurements"])
        acts.append(label)
        action = label
        if policy is not None and rng.random() >= expert_share:
            action, _ = policy.predict(obs, deterministic=True)
        obs, r, terminated, truncated, _ = env.step(action)
        rewards.append(r)
        ends.append(terminated or truncated)
        if terminated or truncated:
            obs, _ = env.reset()
    ends[-1] = True  # the return to go of the last, unfinished episode is cut here
    returns = np.zeros(len(rewards), dtype=np.float32)
    g = 0.0
    for i in range(len(rewards) - 1, -1, -1):
        g = rewards[i] + (0.0 if ends[i] else gamma * g)
        returns[i] = g
    return {
        "bev": np.stack(bevs),
        "measurements": np.stack(meas),
        "actions": np.stack(acts).astype(np.float32),
        "returns": returns,
    }


def warm_start(
    policy: Any,
    env: RoachEnv,
    bc: BCConfig,
    gamma: float,
    seed: int,
    folder: str | Path,
    progress: bool = False,
    resume: bool = False,
) -> dict[str, float]:
    """Behaviour cloning of the rule-based expert, then ``bc.dagger_rounds`` DAgger rounds; resumable.

    Fit 0 clones ``bc.steps`` expert steps; fit k (k >= 1) first drives ``bc.dagger_steps`` steps with the
    policy (DAgger round k) and refits on everything gathered. The demonstrations go to ``.npy`` memmaps in
    ``folder`` as they are gathered (the BEV stack is most of it: ~60 kB a sample at 64 px); after each fit
    the policy weights (``policy_<k>.pt``) and then ``state.json`` (fits done, rows kept, the env's route
    generator, the BC config) are written atomically. ``resume`` continues after the last finished fit, with
    the same result as an uninterrupted run; rows gathered after it are gathered again.
    """
    import torch as th

    folder = Path(folder)
    state_file = folder / BC_STATE
    settings = {"bc": dataclasses.asdict(bc), "env": dataclasses.asdict(env.config), "gamma": gamma}
    settings = json.loads(json.dumps({**settings, "seed": seed}))  # as state.json will read back
    fits, n, stats, buffer = _open_warm_start(policy, env, bc, folder, settings, resume)
    for fit in range(fits, 1 + bc.dagger_rounds):
        if fit == 0 and bc.steps == 0:
            continue  # no cloning fit: DAgger rounds on a policy that already drives (init_policy)
        new = _gather(env, policy, bc, gamma, fit, seed, progress)
        for k, v in new.items():
            buffer[k][n : n + len(v)] = v
            buffer[k].flush()
        n += len(new["actions"])
        del new
        stats = behaviour_clone(policy, {k: v[:n] for k, v in buffer.items()}, bc, seed + fit, progress)
        if fit:
            log.info("DAgger round %d/%d: %d samples", fit, bc.dagger_rounds, n)
        weights = folder / f"policy_{fit + 1}.pt"  # saved by name (its bytes carry the name), then renamed
        th.save(policy.state_dict(), weights.with_suffix(".tmp"))
        os.replace(weights.with_suffix(".tmp"), weights)
        state = {"fits": fit + 1, "rows": n, "env_rng": env.rng_state, "stats": stats, "settings": settings}
        atomic_write_text(state_file, json.dumps(state, indent=2) + "\n")
        (folder / f"policy_{fit}.pt").unlink(missing_ok=True)
    return {**stats, "bc_dagger_rounds": float(bc.dagger_rounds)}


def _open_warm_start(
    policy: Any, env: RoachEnv, bc: BCConfig, folder: Path, settings: dict[str, Any], resume: bool
) -> tuple[int, int, dict[str, Any], dict[str, Any]]:
    """(fits done, rows kept, last fit's stats, the demonstration memmaps) of a warm start: a resumed one
    (its settings must match; the policy and the env's route generator are restored) or a fresh one."""
    import torch as th

    state_file = folder / BC_STATE
    total = bc.steps + bc.dagger_rounds * bc.dagger_steps
    spaces = env.observation_space
    assert isinstance(spaces, gym.spaces.Dict)
    shapes: dict[str, tuple[tuple[int, ...], Any]] = {
        "bev": (tuple(spaces["bev"].shape or ()), np.uint8),
        "measurements": (tuple(spaces["measurements"].shape or ()), np.float32),
        "actions": ((2,), np.float32),
        "returns": ((), np.float32),
    }
    if resume and state_file.is_file():
        state = json.loads(state_file.read_text())
        if state["settings"] != settings:
            raise TrainingError(
                f"{state_file}: --resume with a different warm start; it has {state['settings']}, "
                f"now {settings}"
            )
        fits, n, stats = int(state["fits"]), int(state["rows"]), state["stats"]
        env.rng_state = state["env_rng"]
        policy.load_state_dict(th.load(folder / f"policy_{fits}.pt", weights_only=True), strict=True)
        buffer = {k: np.lib.format.open_memmap(folder / f"{k}.npy", mode="r+") for k in shapes}
        log.info("resuming the warm start after fit %d (%d samples)", fits, n)
        return fits, n, stats, buffer
    folder.mkdir(parents=True, exist_ok=True)
    buffer = {
        k: np.lib.format.open_memmap(folder / f"{k}.npy", mode="w+", dtype=dt, shape=(total, *shape))
        for k, (shape, dt) in shapes.items()
    }
    return 0, 0, {}, buffer


def _gather(
    env: RoachEnv, policy: Any, bc: BCConfig, gamma: float, fit: int, seed: int, progress: bool
) -> dict[str, np.ndarray]:
    """Fit 0's expert demonstrations, or DAgger round ``fit``'s states driven by the policy."""
    if fit == 0:
        return collect_demonstrations(env, bc.steps, gamma, progress=progress)
    return collect_demonstrations(
        env,
        bc.dagger_steps,
        gamma,
        policy=policy,
        expert_share=bc.dagger_expert_share,
        seed=seed + fit,
        progress=progress,
    )


def discard_demonstrations(folder: str | Path) -> None:
    """Delete a finished warm start's memmaps and weights (GBs); its ``state.json`` stays as a record."""
    for path in Path(folder).glob("*.npy"):
        path.unlink()
    for path in Path(folder).glob("policy_*.pt"):
        path.unlink()


def behaviour_clone(
    policy: Any, demos: dict[str, np.ndarray], bc: BCConfig, seed: int, progress: bool = False
) -> dict[str, float]:
    """Fit the Beta log-likelihood of the expert actions, and the value to the returns; final losses.

    The value loss reaches only the critic (its MLP and head): it sees the shared features detached.
    Returns to go are in the hundreds, so their squared error would otherwise swamp the action likelihood
    in the shared BEV encoder (and in the clipped gradient norm).
    """
    import torch as th

    gen = th.Generator().manual_seed(seed)
    opt = th.optim.Adam(policy.parameters(), lr=bc.learning_rate)
    bev = th.as_tensor(demos["bev"])
    meas = th.as_tensor(demos["measurements"])
    lim = 1.0 - bc.action_margin
    actions = th.as_tensor(demos["actions"]).clamp(-lim, lim)
    returns = th.as_tensor(demos["returns"])
    n = len(actions)
    braking = actions[:, 0] < 0
    weights = th.ones(n)
    n_brake = int(braking.sum())
    if bc.brake_share > 0 and 0 < n_brake < n:
        weights[braking] = bc.brake_share * n / n_brake
        weights[~braking] = (1 - bc.brake_share) * n / (n - n_brake)
    n_go = 0
    if bc.standstill_go_share > 0:
        still = meas[:, 4] * MEASUREMENT_SPEED_SCALE < bc.standstill_speed
        go, hold = still & (actions[:, 0] > 0), still & (actions[:, 0] <= 0)
        n_go, n_hold = int(go.sum()), int(hold.sum())
        if n_go and n_hold:
            total = float(weights[still].sum())
            weights[go] *= bc.standstill_go_share * total / float(weights[go].sum())
            weights[hold] *= (1 - bc.standstill_go_share) * total / float(weights[hold].sum())
    policy.set_training_mode(True)
    nll = vloss = float("nan")
    from tqdm.auto import tqdm

    for epoch in tqdm(range(bc.epochs), desc=f"BC fit ({n} samples)", unit="epoch", disable=not progress):
        order = th.randperm(n, generator=gen)
        tot_nll = tot_v = 0.0
        for k in range(0, n, bc.batch_size):
            idx = order[k : k + bc.batch_size]
            m = meas[idx]
            if bc.randomise_previous_control:
                noise = th.rand(len(idx), 3, generator=gen)
                m = th.cat([noise[:, :1], noise[:, 1:2] * 2 - 1, noise[:, 2:], m[:, 3:]], dim=1)
            features = policy.extract_features({"bev": bev[idx], "measurements": m})
            dist = policy._get_action_dist_from_latent(policy.mlp_extractor.forward_actor(features))
            log_prob = dist.log_prob(actions[idx])
            values = policy.value_net(policy.mlp_extractor.forward_critic(features.detach())).squeeze(-1)
            loss_nll = -bc.nll_weight * (weights[idx] * log_prob).mean()
            if bc.mode_weight > 0:
                mode_error = (dist.mode() - actions[idx]).abs().sum(dim=-1)
                loss_nll = loss_nll + bc.mode_weight * (weights[idx] * mode_error).mean()
            loss_v = th.nn.functional.mse_loss(values, returns[idx])
            opt.zero_grad()
            (loss_nll + bc.value_weight * loss_v).backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), bc.max_grad_norm)
            opt.step()
            tot_nll += loss_nll.item() * len(idx)
            tot_v += loss_v.item() * len(idx)
        nll, vloss = tot_nll / n, tot_v / n
        log.info("BC epoch %d/%d: action loss %.3f, value MSE %.3f", epoch + 1, bc.epochs, nll, vloss)
    policy.set_training_mode(False)
    return {
        "bc_action_nll": nll,
        "bc_value_mse": vloss,
        "bc_samples": float(n),
        "bc_braking_frames": float(n_brake),
        "bc_standstill_go_frames": float(n_go),
    }


# ------------------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------------------


def _callbacks(config: TrainConfig, envs: list[RoachEnv], extra: dict[str, Any]) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback

    class RewardParts(BaseCallback):
        """TensorBoard: mean reward parts per episode and the share of each termination reason."""

        def _on_training_start(self) -> None:
            self._sums = [
                dict.fromkeys(("speed", "position", "rotation", "action", "terminal"), 0.0) for _ in envs
            ]
            self._episodes: list[dict[str, float]] = []
            self._reasons: list[str] = []

        def _on_step(self) -> bool:
            for i, (info, done) in enumerate(zip(self.locals["infos"], self.locals["dones"], strict=True)):
                for k, v in info.get("reward_parts", {}).items():
                    self._sums[i][k] += v
                if done:
                    self._episodes.append(dict(self._sums[i]))
                    self._reasons.append(str(info.get("termination")))
                    self._sums[i] = dict.fromkeys(self._sums[i], 0.0)
            return True

        def _on_rollout_end(self) -> None:
            if not self._episodes:
                return
            for k in self._episodes[0]:
                self.logger.record(f"roach/part_{k}", float(np.mean([e[k] for e in self._episodes])))
            for r in sorted(set(self._reasons)):
                self.logger.record(f"roach/end_{r}", self._reasons.count(r) / len(self._reasons))
            self._episodes, self._reasons = [], []

    class AtomicCheckpoint(BaseCallback):
        """A checkpoint at the first rollout start (and at the end of training) past each multiple of
        ``checkpoint_every``: between updates, so ``ckpt_N`` holds every update on its N steps' data and a
        resume loses no collected step."""

        def __init__(self) -> None:
            super().__init__()
            self._next = 0

        def _on_training_start(self) -> None:
            self._next = (self.model.num_timesteps // config.checkpoint_every + 1) * config.checkpoint_every

        def _save_if_due(self) -> None:
            steps = int(self.model.num_timesteps)
            if steps >= self._next:
                path = Path(config.out) / CHECKPOINT_DIR / f"ckpt_{steps:09d}.zip"
                save_checkpoint(self.model, path, config, envs, extra)
                log.info("checkpoint %s", path)
                self._next = (steps // config.checkpoint_every + 1) * config.checkpoint_every

        def _on_rollout_start(self) -> None:
            self._save_if_due()

        def _on_training_end(self) -> None:
            self._save_if_due()

        def _on_step(self) -> bool:
            return True

    class ValueWarmup(BaseCallback):
        """Before each update: the update is critic-only (every parameter outside the value path frozen)
        when its rollout began before ``value_warmup_steps``."""

        def _on_rollout_end(self) -> None:
            rollout = config.ppo.n_steps * config.n_envs
            warming = self.model.num_timesteps - rollout < config.ppo.value_warmup_steps
            for name, param in self.model.policy.named_parameters():
                param.requires_grad_(not warming or name.startswith(VALUE_PARAMETERS))
            self.logger.record("roach/value_warmup", float(warming))

        def _on_step(self) -> bool:
            return True

    cbs: list[Any] = [RewardParts(), AtomicCheckpoint()]
    if config.ppo.value_warmup_steps > 0:
        cbs.append(ValueWarmup())
    if config.ppo.exploration_coef > 0:
        from dtcp_bench.experts.roach.exploration import SuggestAfterFailure

        cbs.append(SuggestAfterFailure())
    if config.progress_bar:
        from stable_baselines3.common.callbacks import ProgressBarCallback

        cbs.append(ProgressBarCallback())
    return cbs


def _load_parent(policy: Any, path: Path, obstacle_channel: bool = False) -> dict[str, Any]:
    """Copy a trained checkpoint's policy weights into ``policy`` (strict); the parent's record.

    A parent trained without the BEV's obstacles channel starts a run with it (``obstacle_channel``) with
    zero weights on that channel in each first convolution: the child then drives exactly as the parent
    until training gives the new channel a use.
    """

    from dtcp_bench.experts.roach.agent import load_policy

    parent, meta = load_policy(path)
    weights = parent.state_dict()
    if obstacle_channel and not meta["config"]["env"].get("obstacle_channel", False):
        weights = _with_zero_input_channel(weights, policy.state_dict())
    try:
        policy.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        raise TrainingError(f"init_policy {path}: its network does not match this run's: {exc}") from None
    return {
        "checkpoint": str(path),
        "sha256": sha256_file(path),
        **{k: meta[k] for k in ("config", "num_timesteps", "bc", "parent") if k in meta},
    }


def _with_zero_input_channel(parent: dict[str, Any], child: dict[str, Any]) -> dict[str, Any]:
    """``parent``'s weights, where a convolution of the child takes one input channel more (the last), with
    zero weights appended for it."""
    import torch as th

    out = dict(parent)
    for key, w in parent.items():
        target = child.get(key)
        if (
            target is None
            or w.ndim != 4
            or target.shape[1] != w.shape[1] + 1
            or target.shape[0] != w.shape[0]
        ):
            continue
        out[key] = th.cat([w, th.zeros_like(w[:, :1])], dim=1)
    return out


def _algorithm(config: TrainConfig) -> Any:
    """SB3's PPO, or :class:`~.exploration.RoachPPO` when the exploration loss is on."""
    if config.ppo.exploration_coef > 0:
        from dtcp_bench.experts.roach.exploration import RoachPPO

        return RoachPPO
    from stable_baselines3 import PPO

    return PPO


def _comparable(cfg: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in cfg.items() if k not in ("total_timesteps", "progress_bar", "out")}


def _resumed_model(
    start: Path, vec: Any, envs: list[RoachEnv], config: TrainConfig
) -> tuple[Any, dict[str, Any]]:
    """(PPO model, roach_meta extras) from the newest checkpoint; its config must match (but for
    ``total_timesteps``), and the generators continue where it left them."""
    model = _algorithm(config).load(str(start), env=vec, device=config.device)
    meta = getattr(model, META_KEY, None)
    if not isinstance(meta, dict) or meta.get("format") != ROACH_FORMAT:
        raise TrainingError(f"{start}: not a Roach training checkpoint (no {META_KEY!r} of {ROACH_FORMAT})")
    saved = _comparable(TrainConfig.from_dict(meta["config"]).to_dict())  # fields added since: defaults
    now = _comparable(config.to_dict())
    if saved != now:
        raise TrainingError(f"{start}: --resume with a different config; checkpoint {saved} vs now {now}")
    _restore_rng(meta["rng"], envs)
    extra = {k: v for k, v in meta.items() if k.startswith("bc") or k == "parent"}
    log.info("resuming from %s at %d steps", start, model.num_timesteps)
    return model, extra


def _new_model(
    vec: Any, envs: list[RoachEnv], config: TrainConfig, resume: bool
) -> tuple[Any, dict[str, Any]]:
    """(PPO model, roach_meta extras) of a fresh run: the parent policy loaded, then the warm start
    (resumable, checkpointed as ``ckpt_000000000.zip`` before PPO starts)."""
    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy

    out, p = Path(config.out), config.ppo
    extra: dict[str, Any] = {}
    explore = {"exploration_coef": p.exploration_coef} if p.exploration_coef > 0 else {}
    model = _algorithm(config)(
        BetaActorCriticPolicy,
        vec,
        learning_rate=p.learning_rate,
        n_steps=p.n_steps,
        batch_size=p.batch_size,
        n_epochs=p.n_epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip_range,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        target_kl=p.target_kl,
        policy_kwargs={**policy_kwargs(), "optimizer_kwargs": {"eps": p.adam_eps}},
        tensorboard_log=str(out / "tb"),
        seed=config.seed,
        device=config.device,
        verbose=0,
        **explore,
    )
    if config.init_policy is not None:
        extra["parent"] = _load_parent(model.policy, Path(config.init_policy), config.env.obstacle_channel)
    if config.bc is not None:
        demo_env = RoachEnv(config.env, seed=config.seed * 1000 + 999)
        stats = warm_start(
            model.policy,
            demo_env,
            config.bc,
            p.gamma,
            config.seed,
            out / BC_DIR,
            progress=config.progress_bar,
            resume=resume,
        )
        extra["bc"] = stats
        demo_env.close()
        # the warm start is kept even if PPO is interrupted before its first checkpoint
        save_checkpoint(model, out / CHECKPOINT_DIR / f"ckpt_{0:09d}.zip", config, envs, extra)
        discard_demonstrations(out / BC_DIR)
    return model, extra


def train_expert(config: TrainConfig, resume: bool = False) -> Path:
    """Train (or resume) a Roach expert; returns the final checkpoint ``OUT/roach_expert.zip``."""
    import torch
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    if config.bc is not None and config.bc.steps == 0 and config.init_policy is None:
        raise ConfigError(None, "bc.steps", "> 0 (or an init_policy for DAgger rounds alone)", 0)
    if config.ppo.exploration_coef < 0:
        raise ConfigError(None, "ppo.exploration_coef", "a number >= 0", config.ppo.exploration_coef)
    if config.ppo.value_warmup_steps < 0:
        raise ConfigError(
            None, "ppo.value_warmup_steps", "an integer >= 0 (env steps)", config.ppo.value_warmup_steps
        )
    torch.set_num_threads(config.torch_threads)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    envs = [RoachEnv(config.env, seed=config.seed * 1000 + i) for i in range(config.n_envs)]
    vec = DummyVecEnv([(lambda e=e: Monitor(e, info_keywords=("termination",))) for e in envs])  # type: ignore[misc]
    start = latest_checkpoint(out) if resume else None
    if resume and start is None and not (config.bc is not None and (out / BC_DIR / BC_STATE).is_file()):
        raise TrainingError(
            f"--resume: no checkpoint in {out / CHECKPOINT_DIR} (expected ckpt_<steps>.zip) and no "
            f"warm start in progress ({out / BC_DIR / BC_STATE})"
        )
    if start is not None:
        model, extra = _resumed_model(start, vec, envs, config)
    else:
        model, extra = _new_model(vec, envs, config, resume)
    atomic_write_text(out / "config.json", json.dumps(config.to_dict(), indent=2) + "\n")
    remaining = max(config.total_timesteps - int(model.num_timesteps), 0)
    if remaining:
        model.learn(
            total_timesteps=remaining,
            callback=_callbacks(config, envs, extra),
            reset_num_timesteps=start is None,
            tb_log_name="ppo",
        )
    final = save_checkpoint(model, out / f"{FINAL_NAME}.zip", config, envs, extra)
    write_agent_spec(final)
    vec.close()
    return final
