"""[sim]: every setting of the simulator, one nested frozen dataclass per subsection.

Each nested class lives in the module that uses it; this module only composes them. There is
no seed here: seeds come from the caller (an episode's generator), so one configuration serves
every Monte-Carlo run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from swabd.core.config import Sections, load, param

from .devices import ArmSettings, CameraSettings, PumpSettings
from .face import FaceSettings
from .locator import LocatorSettings
from .patient import PatientSettings
from .pump_mcu import PumpMcuSettings
from .renderer import RendererSettings
from .rig import RigSettings
from .swab import FilmSettings, GripperSettings, SensorOpticsSettings, SwabSettings
from .throat import ThroatSettings


@dataclass(frozen=True)
class SimSettings:
    """[sim] (nested tables carry no bounds of their own: a plain annotation)."""

    physics_dt_s: float = param("physics substep (contact, arm, pumps)", min=1e-4, max=0.01)
    contact_max_iterations: int = param("Newton iterations per substep, at most", min=1, max=50)
    contact_tolerance_n: float = param("force balance accepted as equilibrium", min=1e-9, max=0.01)
    renderer: RendererSettings  # tactile image appearance
    swab: SwabSettings  # swab geometry
    gripper: GripperSettings  # pneumatic fingers
    film: FilmSettings  # sensor film mechanics
    sensor_optics: SensorOpticsSettings  # film -> image mapping
    throat: ThroatSettings  # tissue geometry and contact
    patient: PatientSettings  # patient randomisation ranges
    arm: ArmSettings  # simulated arm
    pumps: PumpSettings  # simulated pumps
    pump_mcu: PumpMcuSettings  # pump firmware emulator (serial protocol side)
    camera: CameraSettings  # simulated sensor camera timing
    rig: RigSettings  # force-gauge calibration rig
    locator: LocatorSettings  # simulated mouth detection
    face: FaceSettings  # simulated RGB-D view of the face (mouth detection input)


@dataclass(frozen=True, eq=False)
class SimSections(Sections):
    """A configuration read for its [sim] section alone (``hal_sim serve``, the pump MCU)."""

    sim: SimSettings


def load_sim(path: str | Path) -> SimSections:
    """[sim] of the config.toml at ``path``. Its other sections are the daemon's and are not
    checked here: the section registry that names them is the app's, above hal_sim (the daemon
    reading the same file rejects a stray section)."""
    return load(path, SimSections, known=None)
