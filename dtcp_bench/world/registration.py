"""Gymnasium registration of the harness's environments."""

from __future__ import annotations


def register_envs() -> None:
    import gymnasium

    if "dtcp_bench/RouteDrive-v0" in gymnasium.registry:
        return
    gymnasium.register(id="dtcp_bench/RouteDrive-v0", entry_point="dtcp_bench.world.env:RouteDriveEnv")
    gymnasium.register(
        id="dtcp_bench/RouteDriveLite-v0",
        entry_point="dtcp_bench.world.env:RouteDriveEnv",
        kwargs={"config": {"preset": "lite"}},
    )
