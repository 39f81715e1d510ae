"""One exception hierarchy for the harness. Messages name the file, the key, what was expected and what
came."""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from pathlib import Path


class DtcpBenchError(Exception):
    """Base class of every error the harness raises on purpose."""


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """A ' Did you mean "x"?' suffix when a close match exists, else ''."""
    matches = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
    return f' Did you mean "{matches[0]}"?' if matches else ""


class ConfigError(DtcpBenchError):
    """A user file (town, route, agent spec, config) is malformed.

    The message always says which file, which key, what was expected and what was found.
    """

    def __init__(
        self,
        file: str | Path | None,
        key: str,
        expected: str,
        got: object,
        hint: str = "",
    ) -> None:
        self.file = str(file) if file is not None else "<in-memory>"
        self.key = key
        self.expected = expected
        self.got = got
        self.hint = hint
        self.detail = f"key '{key}': expected {expected}, got {got!r}."  # the message without its file
        if hint:
            self.detail += f" {hint.strip()}"
        super().__init__(f"{self.file}: {self.detail}")


class TownError(ConfigError):
    """A town file is malformed or describes an impossible road graph."""


class RouteError(ConfigError):
    """A route or route suite is malformed."""


class ResultsError(ConfigError):
    """A results file (``records.jsonl``, ``manifest.json``, ``summary.json``) is malformed."""


class UnknownNameError(DtcpBenchError, KeyError):
    """A name (town, route, weather, agent, scenario) that does not exist."""

    def __init__(self, kind: str, name: str, choices: Iterable[str], where: str = "") -> None:
        choices = sorted(choices)
        self.kind, self.name, self.choices = kind, name, choices
        loc = f"{where}: " if where else ""
        msg = f"{loc}unknown {kind} {name!r}; expected one of {choices}.{did_you_mean(name, choices)}"
        super().__init__(msg)

    def __str__(self) -> str:  # KeyError quotes its message otherwise
        return str(self.args[0])


class SimulationError(DtcpBenchError):
    """The simulation reached a state it cannot continue from (a bug, not a user error)."""


def check_out_dir(out: str | Path, key: str = "--out") -> None:
    """Refuse an output folder that cannot be made, before any work: it, or the nearest existing folder
    above it, is a file, or that folder is not writable. Creates nothing."""
    import os

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(None, key, "a folder (or a path where one can be made)", f"{out} (a file)")
    parent = out
    while not parent.exists() and not parent.is_symlink():
        if parent.parent == parent:
            return
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(None, key, "a path under a folder", f"{out} ({parent} is a file, not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(None, key, "a path inside a writable folder", f"{out} ({parent} is not writable)")
