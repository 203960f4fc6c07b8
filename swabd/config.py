"""config.toml -> typed, validated, frozen settings.

Each module declares its own section as a frozen dataclass whose fields carry their bounds
(``param(min=..., max=...)``), in the style of Klipper's typed getters. Loading checks every
value's type and range, rejects unknown and missing keys, and raises :class:`ConfigError`
whose message names the key path, the value and what is allowed, e.g.::

    config.toml: avf.mass_kg = -1.0: must be >= 0.001

There are no defaults in code: config.toml is the one source of truth for every parameter.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

#: Top-level sections and the dataclass that owns each (module:Class, resolved on load so a
#: module is imported only when its section is parsed).
SECTIONS: dict[str, str] = {
    "cycle": "swabd.cycle:CycleSettings",
    "loop": "swabd.loop:LoopSettings",
    "daemon": "swabd.daemon:DaemonSettings",
    "tactile": "swabd.tactile:TactileSettings",
    "force": "swabd.force:ForceSettings",
    "avf": "swabd.avf:AvfSettings",
    "motion": "swabd.motion:MotionSettings",
    "sequencer": "swabd.sequencer:SequencerSettings",
    "safety": "swabd.safety:SafetySettings",
    "sim": "hal_sim.settings:SimSettings",
    "log": "swabd.log.writer:LogSettings",
    "pumps": "drivers.pumps:PumpLinkSettings",
    "camera": "drivers.camera:CameraSettings",
    "arm": "drivers.piper:PiperSettings",
    "control": "swabd.control:ControlSettings",
}


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


def param(
    doc: str = "",
    *,
    min: float | None = None,
    max: float | None = None,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
) -> Any:
    """A settings field with its bounds; ``length`` fixes the size of a tuple field."""
    return dataclasses.field(
        metadata={"doc": doc, "min": min, "max": max, "choices": choices, "length": length}
    )


def _check_number(value: Any, kind: type, where: str, meta: dict[str, Any]) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} = {value!r}: must be a {kind.__name__}")
    if kind is int and not isinstance(value, int):
        raise ConfigError(f"{where} = {value!r}: must be an integer")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}: must be finite")
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and value < lo:
        raise ConfigError(f"{where} = {value!r}: must be >= {lo}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where} = {value!r}: must be <= {hi}")
    return kind(value)


def _convert(value: Any, hint: Any, where: str, meta: dict[str, Any]) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} = {value!r}: must be a table [{where}]")
        return parse_section(hint, value, where)
    if origin is tuple:
        args = typing.get_args(hint)
        item = args[0]
        if not isinstance(value, list):
            raise ConfigError(f"{where} = {value!r}: must be an array")
        length = meta.get("length")
        if length is not None and len(value) != length:
            raise ConfigError(f"{where} = {value!r}: must have exactly {length} elements")
        return tuple(_convert(v, item, f"{where}[{i}]", meta) for i, v in enumerate(value))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: must be true or false")
        return value
    if hint in (int, float):
        return _check_number(value, hint, where, meta)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: must be a string")
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            raise ConfigError(f"{where} = {value!r}: must be one of {', '.join(choices)}")
        return value
    if isinstance(hint, types.UnionType):
        raise ConfigError(f"{where}: optional values are not supported; set a value")
    raise TypeError(f"unsupported settings type {hint!r} at {where}")


def parse_section(cls: type[T], raw: dict[str, Any], where: str) -> T:
    """Build the frozen dataclass ``cls`` from the TOML table ``raw`` found at ``where``."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(fields))})"
        )
    values: dict[str, Any] = {}
    for name, field in fields.items():
        key = f"{where}.{name}" if where else name
        if name not in raw:
            raise ConfigError(f"{key}: missing (expected {_describe(hints[name])})")
        values[name] = _convert(raw[name], hints[name], key, dict(field.metadata))
    instance = cls(**values)
    validate = getattr(instance, "validate", None)
    if validate is not None:
        try:
            validate()
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return instance


def _describe(hint: Any) -> str:
    if dataclasses.is_dataclass(hint):
        return "a table"
    return getattr(hint, "__name__", str(hint))


def section_class(name: str) -> type:
    module_name, _, class_name = SECTIONS[name].partition(":")
    return getattr(importlib.import_module(module_name), class_name)


class Config:
    """The whole validated configuration: one attribute per top-level section."""

    def __init__(self, path: Path, raw: dict[str, Any], sections: dict[str, Any]) -> None:
        self.path = path
        self.raw = raw  # kept for logging the configuration as metadata
        self._sections = sections

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["_sections"][name]
        except KeyError:
            raise AttributeError(name) from None

    def replace(self, name: str, **changes: Any) -> Config:
        """A copy with fields of section ``name`` changed (for tests and tools)."""
        sections = dict(self._sections)
        sections[name] = dataclasses.replace(sections[name], **changes)
        return Config(self.path, self.raw, sections)

    def __getstate__(self) -> dict[str, Any]:
        return self.__dict__

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


def load(path: str | Path, sections: tuple[str, ...] | None = None) -> Config:
    """Read and validate ``path``. ``sections`` restricts which sections are parsed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    return loads(text, path, sections)


def loads(text: str, path: str | Path, sections: tuple[str, ...] | None = None) -> Config:
    """Validate configuration ``text``; ``path`` names it in errors (e.g. a log's copy)."""
    path = Path(path)
    prefix = f"{path}: "
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{prefix}not valid TOML: {exc}") from None
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"{prefix}[{unknown[0]}]: unknown section (allowed: {', '.join(SECTIONS)})"
        )
    wanted = sections if sections is not None else tuple(SECTIONS)
    parsed: dict[str, Any] = {}
    for name in wanted:
        if name not in raw:
            raise ConfigError(f"{prefix}[{name}]: missing section")
        try:
            parsed[name] = parse_section(section_class(name), raw[name], name)
        except ConfigError as exc:
            raise ConfigError(f"{prefix}{exc}") from None
    return Config(path, raw, parsed)
