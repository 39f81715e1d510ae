"""Agent specs (``agents/*.toml``): who drives, loaded by entry point only, with a hash of what was loaded.

A spec file::

    name = "rule_based"
    entry_point = "dtcp_bench.experts.rule_based:RuleBasedAgent"   # or "path/to/file.py:Class"
    checkpoint = "rule_based.pt"      # optional, relative to this file; passed as checkpoint=<abs path>
    privileged = false                # optional: obs["privileged"] = env.unwrapped.privileged(bev=bev)
    bev = false                       # optional: render the BEV into obs["privileged"]["bev"]
    description = "..."               # optional, free text

    [kwargs]                          # optional: Class(**kwargs)
    target_speed = 8.0

Relative file paths (a ``.py`` entry point, the checkpoint) are resolved against the spec file's folder. The
evaluator never imports a model or expert package itself: the entry point is the only way in.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from dtcp_bench.errors import ConfigError, did_you_mean
from dtcp_bench.types import Agent


class AgentSpecFile(BaseModel):
    """The schema of an agent spec file, as written."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    entry_point: str
    checkpoint: str | None = None
    kwargs: dict[str, Any] = Field(default_factory=dict)
    privileged: bool = False
    bev: bool = False
    description: str = ""

    @field_validator("entry_point")
    @classmethod
    def _module_colon_class(cls, value: str) -> str:
        module, sep, name = value.rpartition(":")
        if not sep or not module or not name.isidentifier():
            raise ValueError("'package.module:Class' or 'path/to/file.py:Class'")
        return value


@dataclass(frozen=True)
class AgentSpec:
    """A validated spec with its paths resolved and the hash of the spec file and checkpoint bytes."""

    name: str
    entry_point: str
    path: Path  # the spec file, absolute
    checkpoint: Path | None  # absolute, or None
    kwargs: dict[str, Any] = field(default_factory=dict)
    privileged: bool = False
    bev: bool = False
    description: str = ""
    spec_hash: str = ""  # sha256 hex of the spec file bytes followed by the checkpoint bytes

    def identity(self) -> dict[str, Any]:
        """What a result record says about the agent."""
        return {
            "name": self.name,
            "spec_hash": self.spec_hash,
            "entry_point": self.entry_point,
            "spec_path": str(self.path),
            "checkpoint": str(self.checkpoint) if self.checkpoint is not None else None,
            "privileged": self.privileged,
        }


def _hash_path(h: Any, path: Path) -> None:
    if path.is_dir():
        for p in sorted(q for q in path.rglob("*") if q.is_file()):
            h.update(str(p.relative_to(path)).encode())
            h.update(p.read_bytes())
    else:
        h.update(path.read_bytes())


def spec_hash(spec_path: str | Path, checkpoint: str | Path | None = None) -> str:
    """sha256 of the spec file bytes followed by the checkpoint bytes (a folder: its files, sorted)."""
    h = hashlib.sha256(Path(spec_path).read_bytes())
    if checkpoint is not None:
        _hash_path(h, Path(checkpoint))
    return h.hexdigest()


def _spec_choices(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob("*.toml")) if folder.is_dir() else []


def load_agent_spec(spec_path: str | Path) -> AgentSpec:
    """Read and validate an agent spec; errors name the file, the key, what was expected and what came."""
    path = Path(spec_path).expanduser()
    if not path.is_file():
        choices = _spec_choices(path.parent)
        raise ConfigError(
            path,
            "<file>",
            "an existing agent spec file (TOML)",
            "no such file",
            did_you_mean(path.name, choices) + (f" Specs in {path.parent}: {choices}." if choices else ""),
        )
    path = path.resolve()
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(path, "<toml>", "valid TOML", str(exc)) from None
    unknown = sorted(set(raw) - set(AgentSpecFile.model_fields))
    if unknown:  # before pydantic, which would report the key it then misses first
        key = unknown[0]
        raise ConfigError(
            path,
            key,
            f"one of {sorted(AgentSpecFile.model_fields)}",
            key,
            did_you_mean(key, AgentSpecFile.model_fields),
        )
    try:
        parsed = AgentSpecFile.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"]) or "<root>"
        hint = ""
        if err["type"] == "extra_forbidden":
            hint = did_you_mean(str(err["loc"][-1]), AgentSpecFile.model_fields)
        got = "<missing>" if err["type"] == "missing" else err.get("input")
        raise ConfigError(path, key, err["msg"], got, hint) from None
    checkpoint: Path | None = None
    if parsed.checkpoint is not None:
        checkpoint = _resolve(path, parsed.checkpoint)
        if not checkpoint.exists():
            raise ConfigError(
                path,
                "checkpoint",
                "an existing file (relative to the spec)",
                str(checkpoint),
                "Train it first (agents/tcp.toml and agents/dtcp.toml point at `make compare`'s runs).",
            )
    return AgentSpec(
        name=parsed.name,
        entry_point=parsed.entry_point,
        path=path,
        checkpoint=checkpoint,
        kwargs=dict(parsed.kwargs),
        privileged=parsed.privileged,
        bev=parsed.bev,
        description=parsed.description,
        spec_hash=spec_hash(path, checkpoint),
    )


def _resolve(spec_path: Path, relative: str) -> Path:
    p = Path(relative).expanduser()
    return (p if p.is_absolute() else spec_path.parent / p).resolve()


def _is_file_entry(module: str) -> bool:
    return module.endswith(".py") or "/" in module or "\\" in module


def _import_module(spec: AgentSpec, module: str) -> Any:
    if _is_file_entry(module):
        file = _resolve(spec.path, module)
        if not file.is_file():
            raise ConfigError(
                spec.path, "entry_point", "an existing Python file (relative to the spec)", str(file)
            )
        mod_name = "dtcp_bench_agent_" + hashlib.sha256(str(file).encode()).hexdigest()[:16]
        if mod_name in sys.modules:
            return sys.modules[mod_name]
        loader_spec = importlib.util.spec_from_file_location(mod_name, file)
        if loader_spec is None or loader_spec.loader is None:
            raise ConfigError(spec.path, "entry_point", "an importable Python file", str(file))
        mod = importlib.util.module_from_spec(loader_spec)
        sys.modules[mod_name] = mod  # registered first, so dataclasses and pickling inside it work
        try:
            loader_spec.loader.exec_module(mod)
        except Exception as exc:
            del sys.modules[mod_name]
            raise ConfigError(
                spec.path, "entry_point", "a Python file that imports cleanly", f"{type(exc).__name__}: {exc}"
            ) from exc
        return mod
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(
            spec.path, "entry_point", "an importable module 'package.module'", f"{module} ({exc})"
        ) from None


def resolve_entry_point(spec: AgentSpec) -> type:
    """The class an entry point names (imported, never instantiated)."""
    module, _, name = spec.entry_point.rpartition(":")
    mod = _import_module(spec, module)
    cls = getattr(mod, name, None)
    if cls is None:
        public = [n for n in dir(mod) if not n.startswith("_")]
        raise ConfigError(
            spec.path, "entry_point", f"a class defined in {module}", name, did_you_mean(name, public)
        )
    if not callable(cls):
        raise ConfigError(spec.path, "entry_point", "a class (callable)", type(cls).__name__)
    return cls  # type: ignore[no-any-return]


def _check_arguments(spec: AgentSpec, cls: type, kwargs: dict[str, Any]) -> None:
    """Refuse kwargs the class does not take, or a required argument the spec does not give, by key."""
    try:
        signature = inspect.signature(cls)
    except (TypeError, ValueError):  # a builtin or extension class without a signature: let it decide
        return
    params = signature.parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        accepted = None
    else:
        accepted = [n for n, p in params.items() if p.kind is not inspect.Parameter.VAR_POSITIONAL]
    if accepted is not None:
        for name in kwargs:
            if name not in accepted:
                key = "checkpoint" if name == "checkpoint" else f"kwargs.{name}"
                expected = f"an argument of {spec.entry_point}, one of {[n for n in accepted if n != 'self']}"
                raise ConfigError(spec.path, key, expected, name, did_you_mean(name, accepted))
    for name, param in params.items():
        required = param.default is inspect.Parameter.empty and param.kind in (
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
            inspect.Parameter.KEYWORD_ONLY,
        )
        if required and name not in kwargs:
            key = "checkpoint" if name == "checkpoint" else f"kwargs.{name}"
            raise ConfigError(spec.path, key, f"a value ({spec.entry_point} requires {name!r})", "<missing>")


def _names_checkpoint(exc: BaseException, checkpoint: Path) -> bool:
    """Whether an error raised while constructing the agent is about its checkpoint file."""
    path = getattr(exc, "path", None) or getattr(exc, "filename", None) or getattr(exc, "file", None)
    if path is not None:
        try:
            if Path(str(path)).resolve() == checkpoint:
                return True
        except (OSError, ValueError):
            pass
    return str(checkpoint) in str(exc)


def instantiate(spec: AgentSpec) -> Agent:
    """``Class(**kwargs)`` (plus ``checkpoint=<path>`` if the spec has one), checked against Agent.

    Errors name the spec and the key at fault: a kwarg the class does not take (``kwargs.NAME``), a
    checkpoint the agent cannot load (``checkpoint``), a ConfigError of the agent's own (its key, in this
    spec), a wrong value for a kwarg (``kwargs``); anything else is ``entry_point`` (the agent could not be
    set up).
    """
    cls = resolve_entry_point(spec)
    kwargs = dict(spec.kwargs)
    if spec.checkpoint is not None:
        kwargs["checkpoint"] = str(spec.checkpoint)
    _check_arguments(spec, cls, kwargs)
    try:
        agent = cls(**kwargs)
    except ConfigError as exc:  # the agent's own check of its arguments: keep its key, name this spec
        if exc.file != "<in-memory>":  # about a file of its own: say which spec led there
            hint = f"{exc.hint} (setting up the agent of {spec.path})".strip()
            raise ConfigError(exc.file, exc.key, exc.expected, exc.got, hint) from None
        raise ConfigError(spec.path, exc.key, exc.expected, exc.got, exc.hint) from None
    except Exception as exc:  # the agent could not be set up (LB: "Agent couldn't be set up")
        detail = f"{type(exc).__name__}: {exc}"
        if spec.checkpoint is not None and _names_checkpoint(exc, spec.checkpoint):
            raise ConfigError(
                spec.path, "checkpoint", f"a checkpoint {spec.entry_point} can load", detail
            ) from None
        if isinstance(exc, (TypeError, ValueError)) and spec.kwargs:
            raise ConfigError(
                spec.path, "kwargs", f"argument values {spec.entry_point} accepts", detail
            ) from None
        raise ConfigError(spec.path, "entry_point", "an agent that constructs", detail) from exc
    missing = [m for m in ("reset", "act") if not callable(getattr(agent, m, None))]
    if missing or not isinstance(agent, Agent):
        raise ConfigError(
            spec.path,
            "entry_point",
            "a class whose instances have reset(seed=None) and act(obs) -> [throttle, brake, steer]",
            f"{type(agent).__name__} without {missing}",
        )
    return agent


def load_agent(spec_path: str | Path) -> tuple[AgentSpec, Agent]:
    """Validate the spec at ``spec_path`` and instantiate its agent."""
    spec = load_agent_spec(spec_path)
    return spec, instantiate(spec)
