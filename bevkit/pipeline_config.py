"""Pipeline files: the types of their keys, checked against the stage configs' dataclasses,
and the one-line errors that name the key at fault."""
from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]


class PipelineError(ValueError):
    """The pipeline file (or how it is run) is wrong; one line, nothing was written."""


class ConfigError(ValueError):
    """A bad value in one stage table; `key` names the key when it is known."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


# ---------------------------------------------------------------------------- keys and types

@dataclass(frozen=True)
class Key:
    """One allowed key of a stage table. `type`: bool, int, float, str, "list[str]", a
    dataclass (a nested table whose keys are `keys`), or "tables" (a table of named tables,
    each with keys `keys`)."""
    type: Any
    keys: dict[str, "Key"] | None = None


_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
               "list[str]": "a list of strings", "tables": "a table of tables"}


def _type_word(t: Any) -> str:
    return _TYPE_WORDS.get(t, "a table")


def _value_word(v: Any) -> str:
    kinds = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
             dict: "a table"}
    return f"{kinds.get(type(v), type(v).__name__)} ({v!r})" if not isinstance(v, dict) else "a table"


def dataclass_keys(cls: type, exclude: tuple[str, ...] = ()) -> dict[str, Key]:
    """The keys of a config dataclass, typed from its annotations (nested dataclasses become
    nested tables)."""
    hints = typing.get_type_hints(cls)
    keys: dict[str, Key] = {}
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        t = hints[f.name]
        args = typing.get_args(t)
        if len(args) == 2 and type(None) in args:  # `int | None`: the key may be left out, not set to none
            t = next(a for a in args if a is not type(None))
        if dataclasses.is_dataclass(t):
            keys[f.name] = Key(t, dataclass_keys(t))
        elif t in (bool, int, float, str):
            keys[f.name] = Key(t)
        elif typing.get_origin(t) in (tuple, list) and typing.get_args(t)[:1] == (str,):
            keys[f.name] = Key("list[str]")
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no TOML type for {t!r}")
    return keys


def coerce(table: dict, keys: dict[str, Key], where: str) -> dict:
    """Check names and types of a TOML table; returns the values in their Python types
    (nested tables as dicts, lists of strings as tuples). ConfigError names the key."""
    out: dict[str, Any] = {}
    for name, value in table.items():
        key = keys.get(name)
        path = f"{where}{name}"
        if key is None:
            raise ConfigError(f"unknown key ({_closest(str(name), keys, where)})", path)
        t = key.type
        if t is bool:
            ok = isinstance(value, bool)
        elif t is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif t is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        elif t is str:
            ok = isinstance(value, str)
        elif t == "list[str]":
            ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
            value = tuple(value) if ok else value
        elif t == "tables":
            ok = isinstance(value, dict) and all(isinstance(v, dict) for v in value.values())
            if ok:
                value = {n: coerce(v, key.keys or {}, f"{path}.{n}.") for n, v in value.items()}
        else:
            ok = isinstance(value, dict)
            if ok:
                value = coerce(value, key.keys or {}, f"{path}.")
        if not ok:
            raise ConfigError(f"expected {_type_word(t)}, got {_value_word(value)}", path)
        out[name] = value
    return out


def _closest(name: str, keys: dict[str, Key], where: str) -> str:
    """The hint for an unknown key: the same key in a nested table (a key that moved into one),
    else the closest name, else the allowed names."""
    inner = [f"{table}.{k}" for table, key in keys.items() if key.keys and key.type != "tables" for k in key.keys]
    close = [k for k in inner if k.endswith("." + name)] or difflib.get_close_matches(name, list(keys) + inner, n=1)
    return f"did you mean {where}{close[0]}?" if close else f"allowed: {', '.join(keys)}"


def build_dataclass(cls: type, values: dict) -> Any:
    """cls(**values), nested tables built into their dataclasses. A ValueError from a
    __post_init__ becomes a ConfigError naming the key that alone causes it, if one does."""
    hints = typing.get_type_hints(cls)

    def make(vals: dict) -> Any:
        kw = {}
        for k, v in vals.items():
            if isinstance(v, dict):
                try:
                    v = build_dataclass(hints[k], v)
                except ConfigError as e:
                    raise ConfigError(str(e), f"{k}.{e.key}" if e.key else k) from None
            kw[k] = v
        return cls(**kw)

    try:
        return make(values)
    except ConfigError:
        raise
    except ValueError as e:
        for k in values:
            try:
                make({k: values[k]})
            except ValueError as alone:
                msg = str(alone)
                raise ConfigError(msg[len(k) + 1:] if msg.startswith(k + " ") else msg, k) from None
        raise ConfigError(str(e)) from None


# ---------------------------------------------------------------------------- command-line overrides

def parse_assignment(text: str) -> tuple[list[str], Any]:
    """`KEY=VALUE` of `--set`: the dotted key's parts and the value read as TOML (`true`, `4`,
    `2e-4`, `"x"`, `["a", "b"]`); a value that is not TOML is taken as a bare string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"{text!r}: expected KEY=VALUE (e.g. slots.velocity=true)")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def set_nested(values: dict, parts: list[str], value: Any) -> None:
    """values[a][b]... = value for the dotted key a.b...; a key set twice keeps the last value."""
    for part in parts[:-1]:
        inner = values.setdefault(part, {})
        if not isinstance(inner, dict):
            raise ConfigError(f"{'.'.join(parts)}: {part} is not a table")
        values = inner
    values[parts[-1]] = value


def command_values(cls: type, config: Any, sets: tuple[str, ...] | list[str], options: dict) -> dict:
    """A command's keys for the config dataclass `cls`: the --config file's, then the named
    options given (dotted keys; None: not given), then each --set; checked against cls's keys
    and types (ConfigError naming the key)."""
    values: dict = read_toml(config) if config else {}
    for key, value in options.items():
        if value is not None:
            set_nested(values, key.split("."), value)
    for text in sets:
        set_nested(values, *parse_assignment(text))
    try:
        return coerce(values, dataclass_keys(cls), "")
    except ConfigError as e:
        raise ConfigError(f"{e.key}: {e}" if e.key else str(e)) from None


def read_toml(path: Any) -> dict:
    """A TOML file's tables; ConfigError naming the file when it cannot be read or parsed."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: {e.strerror or e}") from None


def key_lines(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(dotted key, type, default, help) for every key of a config dataclass, nested tables
    after the plain keys; the help is the field's `metadata["help"]`."""
    hints = typing.get_type_hints(cls)
    plain, nested = [], []
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            nested += key_lines(t, f"{prefix}{f.name}.")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        shown = "(none)" if default is None else _toml_value(default)
        plain.append((f"{prefix}{f.name}", _type_name(t), shown, f.metadata.get("help", "")))
    return plain + nested


def _type_name(t: Any) -> str:
    args = [a for a in typing.get_args(t) if a is not type(None)]
    if typing.get_origin(t) in (tuple, list):
        return "list of strings"
    if args and len(args) < len(typing.get_args(t)):  # optional
        return _type_name(args[0])
    return {bool: "bool", int: "int", float: "float", str: "string"}.get(t, str(t))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)
