"""Gymnasium registration of the harness's environments."""

from __future__ import annotations

ROUTE_DRIVE_ID = "dtcp_bench/RouteDrive-v0"
ROUTE_DRIVE_LITE_ID = "dtcp_bench/RouteDriveLite-v0"


def register_envs() -> None:
    import gymnasium

    if ROUTE_DRIVE_ID in gymnasium.registry:
        return
    gymnasium.register(id=ROUTE_DRIVE_ID, entry_point="dtcp_bench.world.env:RouteDriveEnv")
    gymnasium.register(
        id=ROUTE_DRIVE_LITE_ID,
        entry_point="dtcp_bench.world.env:RouteDriveEnv",
        kwargs={"config": {"preset": "lite"}},
    )
