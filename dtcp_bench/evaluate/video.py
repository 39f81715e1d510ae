"""Videos of the worst route runs: a deterministic re-run capturing the camera and a top-down view per step.

Each frame is the agent's camera RGB (``env.camera_frame().rgb``, scaled to the top-down view's height) beside
highway-env's own viewer (``env.render()`` with ``render_mode="rgb_array"``), written as a GIF with pillow.
The re-run uses the record's seeds, so it replays the recorded route exactly; ``rerun_matches`` in the index
says whether its score equals the record's.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dtcp_bench.rollout.agent_spec import AgentSpec
from dtcp_bench.rollout.drive import drive
from dtcp_bench.rollout.env import for_agent, make_env
from dtcp_bench.scoring import DEFAULT_CRITERIA, Criteria
from dtcp_bench.types import Agent

log = logging.getLogger(__name__)

VIDEO_VIEW_SIZE = (
    256  # [px] side of the top-down view in videos (only the viewer's size; no effect on physics)
)
VIDEO_STRIDE = 2  # keep every n-th policy step (GIFs of rainy frames compress poorly: ~50 kB a frame)
VIDEO_FPS = 5  # [frames/s] of the GIF: real time at 10 Hz policy steps and the default stride


def side_by_side(camera: np.ndarray, top_down: np.ndarray) -> np.ndarray:
    """The camera image (scaled to the top-down view's height, nearest pixel) left of the top-down view."""
    from PIL import Image

    h = top_down.shape[0]
    cam = np.asarray(camera, dtype=np.uint8)[..., :3]
    if cam.shape[0] != h:
        w = max(1, round(cam.shape[1] * h / cam.shape[0]))
        cam = np.asarray(Image.fromarray(cam).resize((w, h), Image.Resampling.NEAREST))
    return np.concatenate([cam, np.asarray(top_down, dtype=np.uint8)[..., :3]], axis=1)


def write_gif(frames: Sequence[np.ndarray], path: Path, fps: int = VIDEO_FPS) -> None:
    from PIL import Image

    if not frames:
        raise ValueError("no frames to write")
    images = [Image.fromarray(f) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=max(1, round(1000 / fps)),
        loop=0,
        optimize=False,
    )


def worst_records(records: Sequence[Mapping[str, Any]], k: int) -> list[Mapping[str, Any]]:
    """The ``k`` lowest-DS records; ties keep grid order (records are passed in grid order)."""
    order = sorted(range(len(records)), key=lambda i: (float(records[i]["scores"]["score_composed"]), i))
    return [records[i] for i in order[:k]]


def record_worst_routes(
    records: Sequence[Mapping[str, Any]],
    tasks: Mapping[tuple[str, int], Any],
    spec: AgentSpec,
    agent: Agent,
    env_config: dict[str, Any],
    out_dir: Path,
    k: int,
    criteria: Criteria = DEFAULT_CRITERIA,
    agent_period: int = 1,
    stride: int = VIDEO_STRIDE,
) -> list[dict[str, Any]]:
    """Re-run the ``k`` lowest-DS route runs and write ``out_dir/<route>_seed<k>.gif`` for each.

    ``agent_period`` is the evaluation's env ticks per agent decision; frames are taken every ``stride``
    agent decisions, so a GIF plays at the same pace whatever the criteria's tick rate.
    """
    config = {**env_config, "screen_width": VIDEO_VIEW_SIZE, "screen_height": VIDEO_VIEW_SIZE}
    stride = stride * agent_period
    index: list[dict[str, Any]] = []
    env: Any = None
    try:
        for rec in worst_records(records, k):
            if env is None:
                env = make_env(config, render_mode="rgb_array")
                env = for_agent(env, spec.privileged, spec.bev, agent_period)
            task = tasks[(str(rec["route_id"]), int(rec["seed"]))]
            frames: list[np.ndarray] = []
            count = [0]

            def capture(env: Any, frames: list[np.ndarray] = frames, count: list[int] = count) -> None:
                if count[0] % stride == 0:
                    frames.append(side_by_side(env.camera_frame().rgb, env.render()))
                count[0] += 1

            result = drive(
                env,
                agent,
                route_id=task.route_id,
                index=task.route_index,
                seed=task.episode_seed,
                options={"route": task.request},
                criteria=criteria,
                agent_period=agent_period,
                on_step=capture,
            )
            if result.world_failed:  # not reused: the next re-run builds a fresh world
                env.close()
                env = None
            rerun = result.score.to_dict()
            path = out_dir / f"{task.route_id}_seed{task.seed}.gif"
            write_gif(frames, path)
            matches = rerun["scores"] == rec["scores"] and rerun["status"] == rec["status"]
            if not matches:
                log.warning(
                    "video re-run of %s seed %d scored differently from its record", task.route_id, task.seed
                )
            index.append(
                {
                    "route_id": task.route_id,
                    "seed": task.seed,
                    "score_composed": rec["scores"]["score_composed"],
                    "status": rec["status"],
                    "path": str(path),
                    "frames": len(frames),
                    "rerun_matches": bool(matches),
                }
            )
    finally:
        if env is not None:
            env.close()
    return index
