"""What every calibration tool shares: file paths, provenance, progress lines, atomic writes."""

from __future__ import annotations

import hashlib
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Protocol

from swabd.calibration.settings import CalibrationSettings
from swabd.control.sequencer import SequencerSettings
from swabd.core.errors import DataError
from swabd.sensing.force import ForceSettings
from swabd.sensing.tactile import TactileSettings


class CalibrationConfig(Protocol):
    """The sections the calibration files and procedures read, and the file they came from
    (calibration paths are relative to it); the app's ``Config`` has them all."""

    @property
    def path(self) -> Path: ...
    @property
    def calibration(self) -> CalibrationSettings: ...
    @property
    def tactile(self) -> TactileSettings: ...
    @property
    def force(self) -> ForceSettings: ...
    @property
    def sequencer(self) -> SequencerSettings: ...


def config_relative(config: CalibrationConfig, path: str | Path) -> Path:
    """A calibration path from config.toml: relative paths are relative to that file."""
    path = Path(path)
    return path if path.is_absolute() else config.path.resolve().parent / path


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    return sha256_bytes(Path(path).read_bytes())


def provenance(config: CalibrationConfig, tool: str, source: str, **extra: Any) -> dict[str, Any]:
    """Who made a calibration file, when, from what, under which configuration."""
    try:
        config_hash = sha256_file(config.path)
    except OSError:
        config_hash = ""
    return {
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "tool": tool,
        "source": source,
        "host": platform.node(),
        "config_file": str(config.path),
        "config_sha256": config_hash,
        **extra,
    }


def check_provenance(value: Any) -> dict[str, Any]:
    """A loaded provenance table; DataError (without the file name) if it is not one."""
    if not isinstance(value, dict):
        raise DataError("provenance must be a table")
    for key in ("created_utc", "tool", "source"):
        if not isinstance(value.get(key), str) or not value[key]:
            raise DataError(f"provenance.{key} missing")
    return value


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``path`` so a reader sees the old file or the new one, never a half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Progress:
    """One line per step on stderr (stdout keeps the result); silent with ``quiet``."""

    def __init__(self, prefix: str, quiet: bool) -> None:
        self.prefix = prefix
        self.quiet = quiet

    def __call__(self, message: str) -> None:
        if not self.quiet:
            print(f"{self.prefix}: {message}", file=sys.stderr, flush=True)
