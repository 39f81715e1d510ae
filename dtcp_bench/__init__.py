"""dtcp-bench: a benchmark harness for end-to-end driving by imitation learning (TCP vs DTCP) on highway-env."""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]


def _register_envs() -> None:
    """Register the gymnasium ids lazily so `import dtcp_bench` stays light."""
    from dtcp_bench.world import registration

    registration.register_envs()


try:  # registering needs gymnasium only; keep the package importable without it for scoring/report users
    _register_envs()
except ImportError:  # pragma: no cover - gymnasium is a hard dependency, but scoring must not need it
    pass
