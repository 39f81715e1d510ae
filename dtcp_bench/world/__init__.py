"""The driving world: towns, actors, traffic control, weather and the route environment on highway-env.

Importing this package registers the gymnasium ids ``dtcp_bench/RouteDrive-v0`` and
``dtcp_bench/RouteDriveLite-v0``.
"""

from dtcp_bench.world.registration import register_envs

register_envs()
