"""Seed lists as people type them on a command line ("0-4", "0,2,5")."""

from __future__ import annotations

from dtcp_bench.errors import ConfigError


def parse_seeds(text: str) -> list[int]:
    """ "0-4" -> [0..4], "0,2,5" -> [0, 2, 5], "3" -> [3]; ranges and lists mix ("0-2,7"). Sorted, unique."""
    seeds: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                lo_s, hi_s = part.split("-", 1)
                lo, hi = int(lo_s), int(hi_s)
                if hi < lo:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
        except ValueError:
            raise ConfigError(
                None, "--seeds", "'A-B', 'a,b,c' or 'n' with non-negative integers", text
            ) from None
    if not seeds or min(seeds) < 0:
        raise ConfigError(None, "--seeds", "at least one non-negative integer seed", text)
    return sorted(seeds)


def check_seeds(seeds: list[int], key: str = "seeds") -> None:
    """Refuse a seed list that is empty, repeats a seed or holds a negative one, naming ``key``."""
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(None, key, "distinct non-negative integers", seeds)
