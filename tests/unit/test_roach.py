"""The Roach expert: Beta maths, action mapping, wrapper contract, strict checkpoint load, qualification."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dtcp_bench.experts.roach.control import (  # noqa: E402
    MEASUREMENT_NAMES,
    acc_steer_to_control,
    control_to_acc_steer,
)
from dtcp_bench.experts.roach.distributions import BetaDistribution, beta_mode  # noqa: E402


def _inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    return torch.log(torch.expm1(y))


def _dist(alpha: list[float], beta: list[float]) -> BetaDistribution:
    a, b = torch.tensor([alpha]), torch.tensor([beta])
    params = torch.cat([_inverse_softplus(a - 1.0), _inverse_softplus(b - 1.0)], dim=-1)
    return BetaDistribution(2).proba_distribution(params)


def test_beta_parameters_are_softplus_plus_one() -> None:
    d = BetaDistribution(2).proba_distribution(torch.zeros(1, 4))
    assert d.alpha is not None and d.beta is not None
    assert torch.allclose(d.alpha, torch.full((1, 2), math.log(2.0) + 1.0))
    assert torch.allclose(d.beta, torch.full((1, 2), math.log(2.0) + 1.0))


def test_beta_log_prob_entropy_mode_match_torch() -> None:
    alpha, beta = [2.0, 3.5], [5.0, 1.5]
    d = _dist(alpha, beta)
    ref = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta))
    actions = torch.tensor([[-0.5, 0.25]])
    unit = (actions + 1) / 2
    assert torch.allclose(d.log_prob(actions), ref.log_prob(unit[0]).sum(), atol=1e-5)
    assert torch.allclose(d.entropy(), ref.entropy().sum(), atol=1e-5)
    expected_mode = torch.tensor([[(2 - 1) / (2 + 5 - 2), (3.5 - 1) / (3.5 + 1.5 - 2)]]) * 2 - 1
    assert torch.allclose(d.mode(), expected_mode, atol=1e-5)
    # a hand value: Beta(2, 5) at x = 0.25: 30 x (1 - x)^4
    assert math.isclose(
        float(ref.log_prob(torch.tensor(0.25))[0]), math.log(30 * 0.25 * 0.75**4), rel_tol=1e-5
    )


def test_a_sharp_beta_log_prob_is_stable_to_one_float32_step_of_its_parameters() -> None:
    # a cloned policy's Betas reach α + β ~ 3e5; the update's batch recomputes α one float32 step away from
    # the rollout's. In float32, lgamma's cancellation moves log_prob by ~0.1 nats (a PPO ratio of 0.9 for an
    # unchanged policy); the head computes it in float64, so the two agree to the true difference (~1e-6).
    x = torch.tensor([[1.0e5, 5.0e4, 2.0e5, 5.0e4]])  # α = x[:2] + 1, β = x[2:] + 1 (softplus(x) = x here)
    nudged = torch.nextafter(x, torch.full_like(x, math.inf))
    action = torch.tensor([[-1.0 / 3.0, 0.0]])  # at the modes: (α - 1) / (α + β - 2) = 1/3 and 1/2
    lp = BetaDistribution(2).proba_distribution(x).log_prob(action)
    lp_nudged = BetaDistribution(2).proba_distribution(nudged).log_prob(action)
    assert abs(float(lp - lp_nudged)) < 1e-3
    # the hand value: a Beta this sharp is nearly normal, log p(mode) ≈ -log(sqrt(2π) σ) per dimension
    sd = [
        math.sqrt(a * b / ((a + b) ** 2 * (a + b + 1))) for a, b in ((1e5 + 1, 2e5 + 1), (5e4 + 1, 5e4 + 1))
    ]
    assert math.isclose(float(lp), sum(-math.log(math.sqrt(2 * math.pi) * s) for s in sd), abs_tol=1e-2)
    unit = (action + 1) / 2
    f32 = [
        float(
            torch.distributions.Beta(*(torch.nn.functional.softplus(v) + 1).chunk(2, -1)).log_prob(unit).sum()
        )
        for v in (x, nudged)
    ]
    assert abs(f32[0] - f32[1]) > 10 * abs(float(lp - lp_nudged))  # what the float64 head avoids


def test_beta_refuses_parameters_that_are_not_finite() -> None:
    with pytest.raises(FloatingPointError, match="not finite"):
        BetaDistribution(2).proba_distribution(torch.tensor([[0.0, float("nan"), 0.0, 0.0]]))


def test_beta_log_prob_finite_at_bounds() -> None:
    d = _dist([3.0, 3.0], [3.0, 3.0])
    lp = d.log_prob(torch.tensor([[-1.0, 1.0]]))
    assert torch.isfinite(lp).all()


def test_beta_mode_edge_cases() -> None:
    a = torch.tensor([0.5, 2.0, 0.5, 3.0])
    b = torch.tensor([2.0, 0.8, 0.5, 3.0])
    assert torch.allclose(beta_mode(a, b), torch.tensor([0.0, 1.0, 0.5, 0.5]))


def test_samples_and_actions_within_bounds() -> None:
    torch.manual_seed(0)
    d = _dist([1.01, 40.0], [40.0, 1.01])
    for deterministic in (False, True):
        acts = torch.cat([d.get_actions(deterministic=deterministic) for _ in range(200)])
        assert acts.min() >= -1.0 and acts.max() <= 1.0


@pytest.mark.parametrize(
    ("action", "control"),
    [((0.6, -0.2), (0.6, 0.0, -0.2)), ((-0.4, 1.0), (0.0, 0.4, 1.0)), ((2.0, -3.0), (1.0, 0.0, -1.0))],
)
def test_acc_steer_mapping(action: tuple[float, float], control: tuple[float, float, float]) -> None:
    out = acc_steer_to_control(action)
    assert np.allclose(out, control)
    assert np.allclose(control_to_acc_steer(out), np.clip(action, -1, 1))


# ------------------------------------------------------------------------------------------------------------
# wrapper, policy, checkpoints (a small env: the smoke suite)
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def roach_env():
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig

    env = RoachEnv(RoachEnvConfig(suite="smoke"), seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def untrained_checkpoint(tmp_path_factory, roach_env):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy
    from dtcp_bench.experts.roach.train import TrainConfig, policy_kwargs, save_checkpoint, write_agent_spec

    torch.set_num_threads(1)
    model = PPO(
        BetaActorCriticPolicy,
        DummyVecEnv([lambda: roach_env]),
        n_steps=64,
        policy_kwargs=policy_kwargs(),
        seed=3,
    )
    path = save_checkpoint(
        model, tmp_path_factory.mktemp("roach") / "roach_expert.zip", TrainConfig(), [roach_env]
    )
    write_agent_spec(path)
    return model, path


def test_wrapper_spaces_and_named_reward_parts(roach_env) -> None:
    obs, info = roach_env.reset(seed=1)
    assert roach_env.observation_space.contains(obs)
    assert obs["measurements"].shape == (len(MEASUREMENT_NAMES),)
    obs, reward, _, _, info = roach_env.step(np.array([0.5, 0.0], dtype=np.float32))
    assert roach_env.observation_space.contains(obs)
    assert set(info["reward_parts"]) == {"speed", "position", "rotation", "action", "terminal"}
    assert math.isclose(reward, sum(info["reward_parts"].values()))
    assert obs["measurements"][0] == pytest.approx(0.5)  # the throttle just applied
    assert info["expert_action"].shape == (2,)


def test_speed_reward_hand_values() -> None:
    from dtcp_bench.errors import ConfigError
    from dtcp_bench.experts.roach.env_wrapper import RoachEnvConfig, speed_reward

    limit = RoachEnvConfig()
    # Standing where the planner wants 5 m/s on an 11 m/s road: 1 - 5/11 under the limit scale ...
    assert speed_reward(limit, 0.0, 5.0, 11.0) == pytest.approx(6.0 / 11.0)
    desired = RoachEnvConfig.from_dict({"speed_scale": "desired", "speed_scale_floor": 1.0})
    # ... and nothing when the scale is the desired speed, down to a 1.5 m/s creep
    assert speed_reward(desired, 0.0, 5.0, 11.0) == 0.0
    assert speed_reward(desired, 0.0, 1.5, 11.0) == 0.0
    assert speed_reward(desired, 5.0, 5.0, 11.0) == 1.0
    assert speed_reward(desired, 4.0, 5.0, 11.0) == pytest.approx(0.8)
    assert speed_reward(desired, 0.5, 0.0, 11.0) == pytest.approx(0.5)  # the 1 m/s floor at v_des = 0
    assert speed_reward(desired, 3.0, 0.0, 11.0) == -1.0  # clipped, not -2
    with pytest.raises(ConfigError, match="speed_scale_floor"):
        RoachEnvConfig.from_dict({"speed_scale_floor": 0})


def test_random_obstacles_sit_on_road_edges_clear_of_junction_mouths_and_of_each_other() -> None:
    from dtcp_bench.experts.roach import env_wrapper as ew
    from dtcp_bench.world.route import plan_route, random_route
    from dtcp_bench.world.town import load_town

    town = load_town("town01_grid")
    roads = set(town.road_edges())
    placed = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        route = plan_route(town, random_route(town, rng, 600.0, 900.0))
        at = ew.random_obstacle_positions(town, route, 5.0, np.random.default_rng(seed))
        assert at == ew.random_obstacle_positions(town, route, 5.0, np.random.default_rng(seed))
        assert at == sorted(at) and bool(np.all(np.diff(at) >= ew.OBSTACLE_SPACING))
        for s in at:
            k = int(route.edge_index[route.index_at(s)])
            assert route.edges[k] in roads and s >= ew.OBSTACLE_START_CLEAR
            start = route.edge_start_s(k)
            end = route.edge_start_s(k + 1) if k + 1 < len(route.edges) else route.length
            assert s - start >= ew.OBSTACLE_EDGE_CLEAR[0] and end - s >= ew.OBSTACLE_EDGE_CLEAR[1]
        placed += len(at)
        assert ew.random_obstacle_positions(town, route, 0.0, np.random.default_rng(seed)) == []
    assert placed > 0


def test_random_routes_with_obstacles_put_them_in_the_world() -> None:
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig

    config = RoachEnvConfig.from_dict({"routes": "random", "random_obstacles_per_km": 4.0})
    env = RoachEnv(config, seed=3)
    counts = []
    for _ in range(3):
        env.reset()
        u = env.env.unwrapped
        kinds = [item.spec.kind for item in u.scenarios.items]
        assert set(kinds) <= {"obstacle_in_lane"}
        counts.append(len(kinds))
        assert sum(type(o).__name__ == "StaticObstacle" for o in u.road.objects) >= len(kinds)
    assert sum(counts) > 0
    env.close()


def test_mixed_routes_draw_from_the_suite_and_from_random_routes() -> None:
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig

    env = RoachEnv(RoachEnvConfig.from_dict({"suite": "smoke", "routes": "mixed"}), seed=1)
    ids = []
    for _ in range(8):
        env.reset()
        ids.append(env.route_id)
    env.close()
    assert any(i.startswith("random_") for i in ids) and any(not i.startswith("random_") for i in ids)


def test_wrapper_episodes_are_seeded(roach_env) -> None:
    def run() -> list[float]:
        roach_env.reset(seed=5)
        return [roach_env.step(np.array([0.8, 0.1]))[1] for _ in range(15)]

    assert run() == run()


def test_save_load_identical_actions(untrained_checkpoint, roach_env) -> None:
    from dtcp_bench.experts.roach.agent import RoachAgent

    model, path = untrained_checkpoint
    a, b = RoachAgent(path), RoachAgent(path)
    roach_env.reset(seed=2)
    for _ in range(5):
        priv = roach_env.env.unwrapped.privileged(bev=True)
        obs = {"privileged": priv}
        act_a, act_b = a.act(obs), b.act(obs)
        assert np.array_equal(act_a, act_b)
        assert a.last_outputs is not None
        ref, _ = model.predict(
            {"bev": priv["bev"], "measurements": a.last_outputs.measurements}, deterministic=True
        )
        assert np.allclose(a.last_outputs.action, ref, atol=1e-6)
        roach_env.step(a.last_outputs.action)
    out = a.last_outputs
    assert out.alpha.shape == out.beta.shape == (2,) and (out.alpha > 1).all() and (out.beta > 1).all()
    assert out.feature.shape == (256,) and isinstance(out.value, float)
    assert np.all(act_a >= [0, 0, -1]) and np.all(act_a <= [1, 1, 1])


def test_agent_acts_with_the_beta_mean_when_asked(untrained_checkpoint, roach_env) -> None:
    from dtcp_bench.errors import ConfigError
    from dtcp_bench.experts.roach.agent import RoachAgent
    from dtcp_bench.experts.roach.distributions import beta_mode

    _, path = untrained_checkpoint
    mode, mean = RoachAgent(path), RoachAgent(path, action="mean")
    roach_env.reset(seed=4)
    obs = {"privileged": roach_env.env.unwrapped.privileged(bev=True)}
    mode.act(obs), mean.act(obs)
    out_mode, out_mean = mode.last_outputs, mean.last_outputs
    assert out_mode is not None and out_mean is not None
    a, b = out_mean.alpha.astype(np.float64), out_mean.beta.astype(np.float64)
    assert np.allclose(out_mean.action, 2 * a / (a + b) - 1, atol=1e-6)
    m = beta_mode(torch.as_tensor(a), torch.as_tensor(b)).numpy()
    assert np.allclose(out_mode.action, 2 * m - 1, atol=1e-5)
    # the docstring's flat Beta: its mode is a full brake, its mean coasts
    flat_a, flat_b = torch.tensor([1.0001], dtype=torch.float64), torch.tensor([1.04], dtype=torch.float64)
    assert 2 * float(beta_mode(flat_a, flat_b)[0]) - 1 == pytest.approx(-1.0, abs=0.01)
    assert 2 * float(flat_a / (flat_a + flat_b)) - 1 == pytest.approx(-0.0191, abs=1e-3)
    with pytest.raises(ConfigError, match=r"kwargs\.action.*mode.*median"):
        RoachAgent(path, action="median")


def test_obstacle_channel_child_of_a_parent_without_it_drives_as_the_parent(
    untrained_checkpoint, tmp_path
) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dtcp_bench.experts.roach.agent import RoachAgent
    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy
    from dtcp_bench.experts.roach.env_wrapper import RoachEnv, RoachEnvConfig
    from dtcp_bench.experts.roach.train import TrainConfig, _load_parent, policy_kwargs, save_checkpoint

    parent_model, parent_path = untrained_checkpoint
    env = RoachEnv(RoachEnvConfig(suite="smoke", obstacle_channel=True), seed=0)
    obs, _ = env.reset(seed=2)
    priv = env.env.unwrapped.privileged(bev=True)
    assert env.bev_channels[-1] == "obstacles" and obs["bev"].shape[0] == len(priv["bev"]) + 1
    np.testing.assert_array_equal(obs["bev"][:-1], priv["bev"])
    np.testing.assert_array_equal(obs["bev"][-1], priv["bev_obstacles"])
    child = PPO(BetaActorCriticPolicy, DummyVecEnv([lambda: env]), n_steps=64, policy_kwargs=policy_kwargs())
    record = _load_parent(child.policy, parent_path, obstacle_channel=True)
    assert record["checkpoint"] == str(parent_path)
    bev = torch.as_tensor(obs["bev"][None]).clone()
    bev[0, -1] = 255  # whatever the new channel shows, the child starts as its parent
    meas = torch.as_tensor(obs["measurements"][None])
    with torch.no_grad():
        a = child.policy.explain({"bev": bev, "measurements": meas})
        b = parent_model.policy.explain({"bev": bev[:, :-1], "measurements": meas})
    for key in ("alpha", "beta", "value", "feature"):
        assert torch.equal(a[key], b[key]), key
    # the agent of a checkpoint trained with the channel builds it from obs["privileged"]
    config = TrainConfig.from_dict({"env": {"suite": "smoke", "obstacle_channel": True}})
    path = save_checkpoint(child, tmp_path / "child.zip", config, [env])
    agent = RoachAgent(path)
    agent.act({"privileged": priv})
    assert agent.last_outputs is not None
    assert np.allclose(agent.last_outputs.alpha, a["alpha"][0].numpy(), atol=1e-6)
    env.close()


def test_agent_refuses_non_roach_files(tmp_path) -> None:
    import zipfile

    from dtcp_bench.experts.roach.agent import CheckpointError, RoachAgent

    text = tmp_path / "notes.zip"
    text.write_text("hello")
    with pytest.raises(CheckpointError, match=r"notes\.zip"):
        RoachAgent(text)
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("data", json.dumps({"policy_class": "x"}))
    with pytest.raises(CheckpointError, match=r"other\.zip: not a Roach policy"):
        RoachAgent(other)
    with pytest.raises(CheckpointError, match=r"missing\.zip"):
        RoachAgent(tmp_path / "missing.zip")


def test_qualification_refuses_untrained_policy(untrained_checkpoint, tmp_path) -> None:
    from dtcp_bench.evaluate.qualify import QUALIFICATION_SUFFIX, qualify

    _, path = untrained_checkpoint
    ready, verdict = qualify(
        path.with_suffix(".toml"),
        "smoke",
        seeds=[0],
        threshold_ds=80.0,
        out_dir=tmp_path / "q",
        max_routes=1,
        heldout_suite=None,
    )
    assert not ready and "refused" in verdict["message"]
    written = json.loads(path.with_name(path.name + QUALIFICATION_SUFFIX).read_text())
    assert written["ready"] is False and written["global_ds"] < 80.0 and written["heldout"] is None


def test_the_held_out_gate_refuses_an_expert_that_passes_its_training_suite(tmp_path) -> None:
    """Qualification drives the gate's suite too, and both thresholds must hold."""
    from dtcp_bench.evaluate.qualify import qualify

    spec = Path(__file__).resolve().parents[2] / "agents" / "rule_based.toml"
    kwargs = {"seeds": [0], "threshold_ds": 50.0, "max_routes": 1, "heldout_suite": "smoke"}
    ready, verdict = qualify(spec, "smoke", out_dir=tmp_path / "q", heldout_threshold_ds=100.01, **kwargs)
    assert verdict["global_ds"] >= 50.0  # the training suite's gate holds ...
    gate = verdict["heldout"]
    assert gate["suite"] == "smoke" and gate["global_ds"] <= 100.0 and gate["ready"] is False
    assert not ready and "refused" in verdict["message"] and "< 100.0 on smoke" in verdict["message"]
    assert (tmp_path / "q" / "heldout" / "summary.json").is_file()
    ready, verdict = qualify(spec, "smoke", out_dir=tmp_path / "q2", heldout_threshold_ds=50.0, **kwargs)
    assert ready and verdict["heldout"]["ready"] and verdict["message"].startswith("qualified:")


def test_behaviour_clone_weights_braking_and_fits_the_demonstrations(roach_env) -> None:
    """Cloning raises the likelihood of the expert's actions; braking frames get brake_share of the weight."""
    import numpy as np
    import torch as th

    from dtcp_bench.experts.roach.train import BCConfig, behaviour_clone

    rng = np.random.default_rng(0)
    n = 256
    bev = rng.integers(0, 2, (n, 15, 64, 64), dtype=np.uint8) * 255
    meas = rng.uniform(0, 1, (n, 6)).astype(np.float32)
    acc = np.where(np.arange(n) < 32, -0.8, 0.6).astype(np.float32)  # 1 frame in 8 brakes
    demos = {
        "bev": bev,
        "measurements": meas,
        "actions": np.stack([acc, np.full(n, 0.1, np.float32)], axis=1),
        "returns": rng.normal(0, 1, n).astype(np.float32),
    }
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dtcp_bench.experts.roach.distributions import BetaActorCriticPolicy
    from dtcp_bench.experts.roach.train import policy_kwargs

    model = PPO(
        BetaActorCriticPolicy, DummyVecEnv([lambda: roach_env]), policy_kwargs=policy_kwargs(), seed=0
    )
    policy = model.policy

    target = th.as_tensor(demos["actions"]).clamp(-0.9, 0.9)  # BCConfig.action_margin = 0.1

    def fit() -> tuple[float, float]:
        """(NLL, mean L1 of the Beta mode) of the demonstrations."""
        with th.no_grad():
            obs = {"bev": th.as_tensor(bev), "measurements": th.as_tensor(meas)}
            _, log_prob, _ = policy.evaluate_actions(obs, target)
            mode = policy.get_distribution(obs).mode()
        return float(-log_prob.mean()), float((mode - target).abs().sum(dim=-1).mean())

    nll_before, l1_before = fit()
    stats = behaviour_clone(policy, demos, BCConfig(epochs=3, batch_size=32), seed=0)
    assert stats["bc_braking_frames"] == 32 and stats["bc_samples"] == n
    nll_after, l1_after = fit()
    assert nll_after < nll_before - 0.2
    assert l1_after < 0.5 * l1_before


def test_the_shipped_expert_is_the_qualified_one_its_json_describes(roach_env) -> None:
    import hashlib
    from pathlib import Path

    from dtcp_bench.evaluate import load_agent_spec
    from dtcp_bench.experts.roach.agent import RoachAgent

    agents = Path(__file__).resolve().parents[2] / "agents"
    spec = load_agent_spec(agents / "roach.toml")
    info = json.loads((agents / "roach.json").read_text())
    verdict = json.loads((agents / "roach.zip.qualification.json").read_text())
    blob = (agents / "roach.zip").read_bytes()
    assert spec.checkpoint == agents / "roach.zip" and len(blob) <= 10_000_000
    assert hashlib.sha256(blob).hexdigest() == info["sha256"]
    assert verdict["ready"] and verdict["global_ds"] >= verdict["threshold_ds"] == 80.0
    assert info["scores"]["train"]["driving_score"] == verdict["global_ds"]
    assert {"train", "lav"} <= set(info["scores"]) and info["versions"]["stable-baselines3"]
    agent = RoachAgent(spec.checkpoint)
    # the JSON names the run folders relative to the repository; the checkpoint, as its run recorded them
    assert agent.meta["config"]["out"].endswith(info["stages"][-1]["out"])
    assert not any(str(s["out"]).startswith("/") for s in info["stages"])
    roach_env.reset(seed=4)
    control = agent.act({"privileged": roach_env.env.unwrapped.privileged(bev=True)})
    assert np.all(control >= [0, 0, -1]) and np.all(control <= [1, 1, 1])
    assert agent.last_outputs is not None and agent.last_outputs.feature.shape == (256,)


def test_exploration_labels_the_last_100_steps_of_a_failed_episode_and_no_earlier_one() -> None:
    from gymnasium import spaces

    from dtcp_bench.experts.roach.exploration import GO, STOP, TURN, ExplorationRolloutBuffer

    obs = spaces.Dict({"m": spaces.Box(-1, 1, (3,), dtype=np.float32)})
    buffer = ExplorationRolloutBuffer(150, obs, spaces.Box(-1, 1, (2,), dtype=np.float32), n_envs=3)
    assert buffer.suggest(0, 0, 120, "blocked") == 100  # rows 21..120, acc only
    assert buffer.suggest(1, 50, 80, "route_deviation") == 31  # the episode began at row 50
    assert buffer.suggest(2, 0, 40, "completed") == 0  # success: no suggestion
    assert buffer.suggest(2, 41, 60, "red_light") == 20
    assert buffer.suggested[21:121, 0, 0].all() and not buffer.suggested[:21, 0].any()
    assert not buffer.suggested[:, 0, 1].any()
    assert tuple(buffer.suggestion[21, 0, 0]) == GO
    assert buffer.suggested[50:81, 1].all() and not buffer.suggested[:50, 1].any()
    assert tuple(buffer.suggestion[80, 1, 1]) == TURN
    assert not buffer.suggested[:41, 2].any() and tuple(buffer.suggestion[41, 2, 0]) == STOP
    assert buffer.suggested.sum() == 100 + 2 * 31 + 20


def test_suggestion_kl_hand_values() -> None:
    from dtcp_bench.experts.roach.exploration import GO, suggestion_kl

    alpha, beta = torch.tensor([[1.0, 2.5]]), torch.tensor([[1.0, 1.0]])
    prior = torch.tensor([[GO, GO]])
    # KL(Beta(1, 1) ‖ Beta(2.5, 1)) = -E_U[log(2.5 x^1.5)] = -(log 2.5 - 1.5); KL of a Beta to itself is 0
    kl = suggestion_kl(alpha, beta, prior, torch.tensor([[1.0, 1.0]]))
    assert math.isclose(float(kl), 1.5 - math.log(2.5), rel_tol=1e-5)
    assert float(suggestion_kl(alpha, beta, prior, torch.tensor([[0.0, 1.0]]))) == pytest.approx(
        0.0, abs=1e-6
    )
    assert float(suggestion_kl(alpha, beta, prior, torch.tensor([[0.0, 0.0]]))) == 0.0


def test_shipping_drops_the_optimizer_state_and_keeps_the_policy(untrained_checkpoint, tmp_path) -> None:
    import importlib
    import sys
    import zipfile
    from pathlib import Path

    from dtcp_bench.experts.roach.agent import load_policy

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
    try:
        ship = importlib.import_module("ship_roach")
    finally:
        sys.path.pop(0)
    _, path = untrained_checkpoint
    out = tmp_path / "shipped.zip"
    ship.copy_without_optimizer(path, out)
    with zipfile.ZipFile(path) as a, zipfile.ZipFile(out) as b:
        assert set(a.namelist()) - set(b.namelist()) == {ship.OPTIMIZER_MEMBER}
        assert all(a.read(n) == b.read(n) for n in b.namelist())
    original, _ = load_policy(path)
    stripped, _ = load_policy(out)
    for key, value in original.state_dict().items():
        assert torch.equal(value, stripped.state_dict()[key]), key
