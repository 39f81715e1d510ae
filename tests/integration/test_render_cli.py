"""`dtcp-bench render` writes pictures a person can look at; highway-env's viewer is never black headless."""

from __future__ import annotations

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from dtcp_bench.cli import app
from dtcp_bench.world.env import RouteDriveEnv


def test_render_writes_camera_semantic_instance_and_bev_pngs(tmp_path):
    result = CliRunner().invoke(
        app,
        [
            "render",
            "--town",
            "town05_mixed",
            "--seed",
            "0",
            "--weather",
            "HardRainNight",
            "--out",
            str(tmp_path),
            "--steps",
            "3",
            "--size",
            "128",
        ],
    )
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == sorted(
        f"town05_mixed_seed0_HardRainNight_{kind}.png" for kind in ("camera", "semantic", "instance", "bev")
    )
    camera = np.asarray(Image.open(tmp_path / "town05_mixed_seed0_HardRainNight_camera.png"))
    assert camera.shape == (128, 128, 3) and camera.mean() > 10  # a night frame, but never black
    semantic = np.asarray(Image.open(tmp_path / "town05_mixed_seed0_HardRainNight_semantic.png"))
    assert len(np.unique(semantic.reshape(-1, 3), axis=0)) >= 4  # road, lines, sidewalk, ego at least


def test_render_refuses_an_unknown_town_with_a_suggestion(tmp_path):
    result = CliRunner().invoke(app, ["render", "--town", "town05_mixd", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert 'Did you mean "town05_mixed"' in result.output


def test_highway_env_viewer_is_not_black_headless():
    """Probe gotcha 1: under SDL_VIDEODRIVER=dummy highway-env disables its viewer and renders zeros."""
    env = RouteDriveEnv(config={"preset": "lite", "render_camera": False}, render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image is not None and image.max() > 0
    assert env.enable_auto_render is False  # gotcha 2: no discarded intermediate frames are rendered


def test_nothing_is_rendered_that_nobody_asked_for():
    env = RouteDriveEnv(config={"preset": "lite", "render_camera": False})
    obs, _ = env.reset(seed=0)
    env.step(np.array([0.3, 0.0, 0.0]))
    assert env._camera is None and env._bev is None  # neither sensor was built
    assert obs["image"].max() == 0
    env.unwrapped.privileged(bev=False)
    assert env._bev is None
