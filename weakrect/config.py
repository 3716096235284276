"""Typed configs: one dataclass field per setting, merged strictly (an unknown key is an error).

A setting is declared once, as a field of a section dataclass made with :func:`setting`::

    @dataclass(frozen=True)
    class SamplingConfig:
        SECTION: ClassVar[str] = "sampling"
        every: int = setting(10, "Key frame every N source frames.", group="input")

Its command-line flag (``--every``), its config-file key (``[sampling] every = 10``), its
``--set sampling.every=10`` override and its manifest entry all derive from that field and share
its name. A *root* config (``PreprocessConfig``, ``TrainConfig``) is a dataclass whose fields are
sections. Values are resolved in this order, each overriding the one before: the field defaults, a
named preset, ``--config FILE``, ``--set section.key=value``, explicit flags.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from .errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

T = TypeVar("T")


def setting(
    default: Any = dataclasses.MISSING,
    help: str = "",
    *,
    group: str | None = None,
    choices: Iterable[str] | None = None,
    default_factory: Any = dataclasses.MISSING,
    cli: bool = True,
    metavar: str | None = None,
) -> Any:
    """A config field carrying its help text, its ``--help`` group and its allowed values.

    ``cli=False`` keeps a field out of the command line (it stays reachable with ``--set`` and
    config files).
    """
    metadata = {
        "help": help,
        "group": group,
        "choices": tuple(choices) if choices else None,
        "cli": cli,
        "metavar": metavar,
    }
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def field_types(cls: type) -> dict[str, Any]:
    """The resolved annotation of every field of dataclass ``cls`` (``int``, ``float | None``, ...)."""
    return typing.get_type_hints(cls)


def base_type(annotation: Any) -> tuple[type, bool]:
    """``(scalar type, optional)`` of an annotation such as ``int``, ``float | None`` or ``str``."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if args and len(args) == 1 and type(None) in typing.get_args(annotation):
        return args[0], True
    return annotation, False


def section_fields(root_cls: type) -> dict[str, type]:
    """``{section name: section dataclass}`` of a root config, in declaration order."""
    types = field_types(root_cls)
    return {f.name: types[f.name] for f in dataclasses.fields(root_cls) if dataclasses.is_dataclass(types[f.name])}


def validate_sections(root: Any) -> None:
    """Run the ``validate`` of each section of a root config that has one."""
    for name in section_fields(type(root)):
        validate = getattr(getattr(root, name), "validate", None)
        if validate is not None:
            validate()


def check(obj: Any, name: str, condition: bool, rule: str) -> None:
    """Raise ConfigError naming the setting ``name`` of section ``obj`` (its flag and its key) unless
    ``condition`` holds."""
    if not condition:
        section = getattr(obj, "SECTION", None)
        key = f"{section}.{name}" if section else name
        raise ConfigError(f"--{name.replace('_', '-')} ({key}) {rule}, got {getattr(obj, name)!r}")


def require(condition: bool, message: str) -> None:
    """Raise ConfigError(message) unless condition holds."""
    if not condition:
        raise ConfigError(message)


def _coerce(cls: type, name: str, value: Any, where: str) -> Any:
    """``value`` as the field's type: ints stay ints, an int is accepted for a float, nothing else is
    converted (a config file's ``"3"`` for an int is an error, not a guess)."""
    kind, optional = base_type(field_types(cls)[name])
    kind = typing.get_origin(kind) or kind
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{where}: {name} cannot be empty")
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        if not math.isfinite(value):  # NaN or inf is never a setting: it trained to NaN (--lr inf)
            raise ConfigError(f"{where}: {name} must be a finite number, got {value!r}")
        return float(value)
    if kind in (int, float, str, bool) and not (
        isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    ):
        raise ConfigError(f"{where}: {name} must be {kind.__name__}, got {value!r}")
    if kind is list and not isinstance(value, list):
        raise ConfigError(f"{where}: {name} must be a list, got {value!r}")
    choices = next(f for f in dataclasses.fields(cls) if f.name == name).metadata.get("choices")
    if choices and value not in choices:
        raise ConfigError(f"{where}: {name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def merge(cls: type[T], values: Mapping[str, Any] | None = None, **overrides: Any) -> T:
    """Build dataclass ``cls`` from ``values`` and ``overrides``; unknown keys raise ConfigError.

    A field whose type is itself a dataclass (a section) takes a mapping, merged the same way.
    """
    merged = dict(values or {})
    merged.update(overrides)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    where = getattr(cls, "SECTION", None) or cls.__name__
    unknown = sorted(set(merged) - names)
    if unknown:
        raise ConfigError(f"unknown setting(s) in [{where}]: {', '.join(unknown)}")
    types = field_types(cls)
    kwargs = {}
    for name, value in merged.items():
        if dataclasses.is_dataclass(types[name]):
            if dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            if not isinstance(value, Mapping):
                raise ConfigError(f"[{name}] must be a table of settings, got {value!r}")
            kwargs[name] = merge(types[name], value)
        else:
            kwargs[name] = _coerce(cls, name, value, f"[{where}]")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        validate()
    return obj


def to_dict(obj: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (possibly nested) dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(obj), default=_jsonable))


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    return str(value)


def fingerprint(data: Any) -> str:
    """A short stable hash of JSON-ready data, used to tell configurations apart."""
    text = json.dumps(data, sort_keys=True, default=_jsonable)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def deep_update(base: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``update`` merged in, section by section (``base`` is not modified)."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in base.items()}
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = {**out[key], **value}
        else:
            out[key] = dict(value) if isinstance(value, Mapping) else value
    return out


# --- files and overrides ----------------------------------------------------------------------


def load_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; ConfigError naming the file when it cannot be read or parsed."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Sections of settings from a ``.toml`` file, or from a JSON file that holds them under
    ``"config"`` (a dataset's ``manifest.json``, a run's ``config.json``) or at top level."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot read config file {path}: {exc}") from exc
        data = data.get("config", data) if isinstance(data, dict) else data
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path} holds no table of settings")
        return data
    return load_toml(path)


def parse_value(text: str) -> Any:
    """A ``--set`` value as TOML reads it (``3``, ``0.5``, ``true``, ``"lzf"``, ``[1, 2]``); a bare word
    that is not TOML is taken as a string (``--set shards.compression=gzip``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_overrides(items: Iterable[str], root_cls: type) -> dict[str, dict[str, Any]]:
    """``["section.key=value", ...]`` as nested sections; unknown sections or keys raise ConfigError."""
    sections = section_fields(root_cls)
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise ConfigError(f"--set {item!r}: expected section.key=value (e.g. sampling.every=5)")
        if section not in sections:
            raise ConfigError(f"--set {item!r}: unknown section {section!r}; known: {', '.join(sections)}")
        if name not in {f.name for f in dataclasses.fields(sections[section])}:
            raise ConfigError(f"--set {item!r}: [{section}] has no setting {name!r}")
        out.setdefault(section, {})[name] = parse_value(text.strip())
    return out


def to_toml(sections: Mapping[str, Mapping[str, Any]], header: str = "") -> str:
    """Sections of scalar settings (and lists of scalars) as TOML that :func:`load_toml` reads back
    to the same values. ``None`` values are left out (an absent key takes the field's default, and
    every field that may be None defaults to None)."""
    lines = [f"# {line}" for line in header.splitlines()]
    for name, values in sections.items():
        if lines:
            lines.append("")
        lines.append(f"[{name}]")
        for key, value in values.items():
            if value is not None:
                lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {value!r} to TOML")


# --- presets and resolution -------------------------------------------------------------------


def preset_names(package: str) -> list[str]:
    """The presets shipped in ``package``'s ``presets/`` folder (``<name>.toml``), sorted."""
    from importlib import resources

    folder = resources.files(package) / "presets"
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_preset(package: str, name: str) -> dict[str, Any]:
    """The sections of preset ``name`` of ``package``; ConfigError naming the known presets."""
    from importlib import resources

    names = preset_names(package)
    if name not in names:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(names)}")
    text = (resources.files(package) / "presets" / f"{name}.toml").read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:  # pragma: no cover - the shipped files are tested
        raise ConfigError(f"preset {name} is not valid TOML: {exc}") from exc


def resolve(root_cls: type[T], *layers: Mapping[str, Any] | None) -> T:
    """Root config ``root_cls`` from its defaults and ``layers`` of sections, each overriding the ones
    before it (preset, config file, ``--set``, flags); merged strictly."""
    values: dict[str, Any] = {}
    for layer in layers:
        if layer:
            values = deep_update(values, layer)
    return merge(root_cls, values)
