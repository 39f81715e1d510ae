"""The one config idiom: frozen pydantic dataclasses that refuse unknown keys and wrong types, and
:func:`build`, which makes one from a mapping and reports any mistake as a :class:`ConfigError` naming the
file, the (dotted) key, what was expected and what came.

Every user-facing config (the experts', the controller's, the trainers', the network's, the study
profile's) is declared ``@pydantic_dataclass(frozen=True, config=CONFIG)``, so ``dataclasses.asdict``,
``fields`` and ``replace`` keep working for every caller, and direct construction is checked too.

Validation never changes a value. Configs are recorded (checkpoints, manifests, hashes, study ledgers) and
compared on resume, so a coerced value would silently break that match: :data:`CONFIG` is strict (``"3"``
is not 3, a list is not a tuple, a str is not a Path), and a float field is annotated :data:`Real`, which
takes an int as given (1 stays 1, not 1.0, in every record) where strict pydantic would turn it into a float.
A path field is :data:`FolderPath`, which takes a str as well, as given.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import ConfigDict, ValidationError, ValidatorFunctionWrapHandler, WrapValidator
from pydantic.dataclasses import dataclass as pydantic_dataclass

from dtcp_bench.errors import ConfigError, did_you_mean

__all__ = ["CONFIG", "FolderPath", "Real", "build", "config_error", "pydantic_dataclass"]

T = TypeVar("T")

CONFIG = ConfigDict(extra="forbid", strict=True)  # the settings every config dataclass is declared with

UNKNOWN_KEY_ERRORS = ("unexpected_keyword_argument", "extra_forbidden")
MISSING_ERRORS = ("missing_argument", "missing")
EXPECTED_BY_ERROR = {  # pydantic error type -> the words of "expected ..."
    "int_type": "an integer",
    "int_from_float": "an integer",
    "float_type": "a number",
    "finite_number": "a finite number",
    "bool_type": "true or false",
    "string_type": "a string",
    "dict_type": "a table of keys and values",
    "tuple_type": "a tuple",
    "list_type": "a list",
}


def _int_as_given(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
    if isinstance(value, int) and not isinstance(value, bool):
        return value  # recorded as given: an int 1 for a float field stays 1 in every hash
    return handler(value)


Real = Annotated[float, WrapValidator(_int_as_given)]
"""A float field that takes an int unchanged (``bool`` is refused, as strict mode refuses it)."""


def _str_as_given(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
    return value if isinstance(value, str) else handler(value)  # kept as given, as for Real


FolderPath = Annotated[Path, WrapValidator(_str_as_given)]
"""A Path field that also takes a str, unchanged (callers and records turn it into a Path or a str)."""


def _expected(error: Mapping[str, Any]) -> str:
    """The ``expected`` words for one pydantic error."""
    kind, ctx = error["type"], error.get("ctx") or {}
    if kind in EXPECTED_BY_ERROR:
        return EXPECTED_BY_ERROR[kind]
    if kind == "literal_error":
        return f"one of {ctx['expected']}"
    if kind == "is_instance_of":
        return f"a {ctx['class']}"
    if kind in ("dataclass_exact_type", "dataclass_type"):
        return f"a {ctx.get('class_name', 'config')}"
    msg = str(error["msg"])
    return msg.removeprefix("Input should be ").removeprefix("Value error, ")


def _field_names(cls: Any) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def config_error(
    exc: ValidationError, cls: Any, key: str = "", file: str | Path | None = None
) -> ConfigError:
    """The ConfigError of ``exc`` (raised building ``cls``): its first unknown key, else its first error,
    named ``key.field`` (``key`` empty: the field alone); an unknown key gets the nearest field suggested."""
    errors = sorted(exc.errors(), key=lambda e: e["type"] not in UNKNOWN_KEY_ERRORS)  # stable: keeps order
    error = errors[0]
    loc = ".".join(str(part) for part in error["loc"])
    dotted = ".".join(part for part in (key, loc) if part)
    if error["type"] in UNKNOWN_KEY_ERRORS:
        name = str(error["loc"][-1])
        names = _field_names(cls)
        return ConfigError(file, dotted, f"a {cls.__name__} field", name, did_you_mean(name, names))
    if error["type"] in MISSING_ERRORS:
        return ConfigError(file, dotted, "a value (the field is required)", "<missing>")
    hint = ""
    if error["type"] == "literal_error":  # a name: suggest the nearest allowed one
        hint = did_you_mean(str(error.get("input")), re.findall(r"'([^']*)'", str(error["ctx"]["expected"])))
    return ConfigError(file, dotted, _expected(error), error.get("input"), hint)


@functools.cache
def _nested_configs(cls: Any) -> dict[str, Any]:
    """Fields of ``cls`` whose type is a config dataclass (or one or None): field name -> that class."""
    try:
        hints = typing.get_type_hints(cls)
    except NameError:  # an annotation only a type checker sees: no nested config is built from a mapping
        return {}
    out = {}
    for name in _field_names(cls):
        candidates = [t for t in typing.get_args(hints[name]) if t is not type(None)] or [hints[name]]
        if len(candidates) == 1 and dataclasses.is_dataclass(candidates[0]):
            out[name] = candidates[0]
    return out


def build(cls: type[T], values: Mapping[str, Any], key: str = "", file: str | Path | None = None) -> T:
    """``cls(**values)`` for a config dataclass, checked: a nested config given as a mapping is built the
    same way (its keys named ``key.field.sub``); any unknown key or wrong value raises a ConfigError naming
    ``file`` and the dotted key. Errors a config's own ``__post_init__`` raises pass through as they are."""
    if not isinstance(values, Mapping):
        raise ConfigError(file, key or "<config>", f"a table of {cls.__name__} fields", values)
    values = dict(values)
    names = _field_names(cls)
    for name in values:  # first, and for a plain dataclass too
        if name not in names:
            dotted = ".".join(p for p in (key, str(name)) if p)
            raise ConfigError(file, dotted, f"a {cls.__name__} field", name, did_you_mean(str(name), names))
    nested: dict[str, Any] = _nested_configs(cls)  # type: ignore[arg-type]  # a class is hashable
    for name, sub in nested.items():
        if isinstance(values.get(name), Mapping):
            values[name] = build(sub, values[name], ".".join(p for p in (key, name) if p), file)
    try:
        return cls(**values)
    except ValidationError as exc:
        raise config_error(exc, cls, key, file) from None
    except TypeError as exc:  # a plain dataclass, or a __post_init__ comparing values of the wrong type
        raise ConfigError(file, key or "<config>", f"{cls.__name__} values", f"{values} ({exc})") from None
