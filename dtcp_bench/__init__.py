"""dtcp-bench: a benchmark harness for end-to-end driving by imitation learning (TCP vs DTCP) on
highway-env.

Importing ``dtcp_bench`` stays light (scoring and report users need neither gymnasium nor torch). The
gymnasium ids ``dtcp_bench/RouteDrive-v0`` and ``dtcp_bench/RouteDriveLite-v0`` are registered by
``import dtcp_bench.world``, and also by ``import dtcp_bench`` when gymnasium has already been imported.
"""

from __future__ import annotations

import sys

__version__ = "0.1.0"

__all__ = ["__version__"]

if "gymnasium" in sys.modules:
    from dtcp_bench.world import registration as _registration

    _registration.register_envs()
