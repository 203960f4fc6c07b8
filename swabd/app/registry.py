"""The section registry: every top-level section of config.toml and the class that owns it.

As Klipper's ``load_config`` and python-can's table of interfaces, the registry sits at the top
of the house and :mod:`swabd.core.config`, the loader, at the bottom: the loader knows no
module, and the registry is the one place that names them all. :class:`Config` is the whole
configuration, one typed field per section, so ``config.safety.soft_force_limit_n`` is a
float to a type checker too.

Lower layers never import this module: a function there that reads several sections takes a
``typing.Protocol`` of them, defined in its own layer (e.g. :class:`swabd.control.cycle.
CycleConfig`), which :class:`Config` satisfies structurally.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar, cast

from drivers.camera import CameraSettings
from drivers.locator_http import LocatorLinkSettings
from drivers.piper import PiperSettings
from drivers.pumps import PumpLinkSettings
from drivers.realsense import RealSenseSettings
from hal_sim.settings import SimSettings
from swabd.app.console_settings import ConsoleSettings
from swabd.app.ctl import ControlSettings
from swabd.app.daemon_settings import DaemonSettings
from swabd.calibration.settings import CalibrationSettings
from swabd.control.avf import AvfSettings
from swabd.control.cycle import CycleSettings
from swabd.control.limits import check_limits
from swabd.control.loop import LoopSettings
from swabd.control.motion import MotionSettings
from swabd.control.safety import SafetySettings
from swabd.control.sequencer import SequencerSettings
from swabd.core import config as loader
from swabd.core.config import Sections
from swabd.log.live import LiveSettings
from swabd.log.writer import LogSettings
from swabd.sensing.force import ForceSettings
from swabd.sensing.position import PositionSettings
from swabd.sensing.tactile import TactileSettings


@dataclass(frozen=True, eq=False)
class Config(Sections):
    """The whole validated configuration (plus ``path``, ``raw`` and ``replace`` of
    :class:`~swabd.core.config.Sections`). Field order is the order sections are checked and
    listed in errors."""

    cycle: CycleSettings
    loop: LoopSettings
    daemon: DaemonSettings
    tactile: TactileSettings
    force: ForceSettings
    calibration: CalibrationSettings
    avf: AvfSettings
    motion: MotionSettings
    sequencer: SequencerSettings
    safety: SafetySettings
    position: PositionSettings
    sim: SimSettings
    log: LogSettings
    pumps: PumpLinkSettings
    camera: CameraSettings
    arm: PiperSettings
    locator: LocatorLinkSettings
    realsense: RealSenseSettings
    control: ControlSettings
    live: LiveSettings
    console: ConsoleSettings

    def validate(self) -> None:
        """The rules across sections (the control layer's: the sequencer's and the motion
        smoother's limits within the supervisor's); a part of the sections skips them."""
        check_limits(self)


#: Every section config.toml may have, in the order errors list them.
SECTION_NAMES: tuple[str, ...] = loader.section_names(Config)

S = TypeVar("S", bound=Sections)
T = TypeVar("T")


def load(path: str | Path) -> Config:
    """Read and validate the whole configuration at ``path``."""
    return loader.load(path, Config, SECTION_NAMES)


def loads(text: str, path: str | Path) -> Config:
    """Validate the whole configuration ``text``; ``path`` names it in errors."""
    return loader.loads(text, path, Config, SECTION_NAMES)


def load_sections(path: str | Path, schema: type[S]) -> S:
    """Only the sections of ``schema`` (a :class:`Sections` subclass naming some of
    :class:`Config`'s fields), for a tool or test that needs no more; every other section of
    the file must still be one the registry knows."""
    return loader.load(path, _registered(schema), SECTION_NAMES)


def loads_sections(text: str, path: str | Path, schema: type[S]) -> S:
    """:func:`load_sections` of configuration ``text``."""
    return loader.loads(text, path, _registered(schema), SECTION_NAMES)


def load_section(path: str | Path, cls: type[T]) -> T:
    """The one section of class ``cls`` (e.g. ``ControlSettings``: ``[control]``), for a tool
    that reads no other; :func:`load_sections` with a schema of that section alone."""
    name, schema = _schema_of(cls)
    return cast(T, getattr(load_sections(path, schema), name))


def loads_section(text: str, path: str | Path, cls: type[T]) -> T:
    """:func:`load_section` of configuration ``text``."""
    name, schema = _schema_of(cls)
    return cast(T, getattr(loads_sections(text, path, schema), name))


def _schema_of(cls: type) -> tuple[str, type[Sections]]:
    names = [name for name, hint in typing.get_type_hints(Config).items() if hint is cls]
    if len(names) != 1:
        raise TypeError(f"{cls.__name__}: not the class of one registered section")
    schema = dataclasses.make_dataclass(
        f"Only_{names[0]}", [(names[0], cls)], bases=(Sections,), frozen=True, eq=False
    )
    return names[0], schema


def _registered(schema: type[S]) -> type[S]:
    """``schema``, if each of its sections is a section of :class:`Config` with the same class
    (a part must validate a section as the whole configuration does)."""
    ours, theirs = typing.get_type_hints(Config), typing.get_type_hints(schema)
    for name in loader.section_names(schema):
        if ours.get(name) is not theirs[name]:
            raise TypeError(f"{schema.__name__}.{name}: not a registered section of that class")
    return schema
