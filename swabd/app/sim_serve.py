"""``swabd sim-serve``: the simulated patient and hardware in real time, as a process.

``swabd sim-serve --config PATH [--seed S] [--paths-file FILE] [--real-time-factor F]`` runs
:func:`hal_sim.serve.start_serve` (the world, the pump MCU and Piper emulators on
pseudo-terminals, the MJPEG camera stream, the mouth, truth, trace and episode endpoints; see
that module) until SIGTERM or SIGINT. It is the composition root hal_sim needs: each episode's
mouth locator runs the daemon's own detection (:mod:`swabd.evaluation.sim_locate`) with the
``[position]`` settings, which hal_sim does not import. It prints the device paths as one JSON
line, then ``ready``; ``--paths-file`` also writes them atomically (what ``swabd run --devices``
reads: ``swabd loopback``, ``swabd soak``).

Exit status: 0 when stopped by a signal, 2 for a configuration error (one line), 1 when it
cannot start or a server thread died.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.piper import PiperSettings
from hal_sim.locator import SimMouthLocator
from hal_sim.pump_firmware import FirmwareError
from hal_sim.serve import PUMP_BACKENDS, ServeHandle, start_serve
from hal_sim.settings import SimSettings
from hal_sim.world import SimWorld
from swabd.app.registry import load_sections
from swabd.core.config import ConfigError, Sections
from swabd.evaluation.sim_locate import GivenLandmarkDetection
from swabd.sensing.position import PositionSettings
from swabd.sensing.position.detect import FrameDetection, Rejection


@dataclass(frozen=True, eq=False)
class SimServeSections(Sections):
    """The sections it reads: the simulator, and the RGB-D camera with its detection."""

    sim: SimSettings
    position: PositionSettings
    arm: PiperSettings  # the arm's own TCP limits, which the emulated controller keeps


def start(
    sim: SimSettings,
    position: PositionSettings,
    seed: int,
    real_time_factor: float,
    arm: PiperSettings,
    pumps: str = "emulator",
) -> ServeHandle:
    """hal_sim's serve in this process, its locators running the daemon's detection."""

    def make_locator(
        world: SimWorld, rng: np.random.Generator
    ) -> SimMouthLocator[FrameDetection | Rejection]:
        return SimMouthLocator(world, position, GivenLandmarkDetection(position), rng)

    tcp_limits = (arm.tcp_max_speed_mps, arm.tcp_max_accel_mps2)
    return start_serve(sim, make_locator, seed, real_time_factor, tcp_limits, pumps)


def write_paths(path: str | Path, paths: dict[str, Any]) -> None:
    """Write the paths JSON atomically (a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(paths, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def add_parser(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    add_config: Callable[[argparse.ArgumentParser], None],
) -> None:
    parser = sub.add_parser(
        "sim-serve",
        help="the simulated patient and hardware in real time, behind the real device protocols",
    )
    add_config(parser)
    parser.add_argument("--seed", type=int, default=0, help="patient and noise seed")
    parser.add_argument("--paths-file", help="also write the device paths JSON here")
    parser.add_argument(
        "--real-time-factor", type=float, default=1.0, help="world seconds per wall second"
    )
    parser.add_argument(
        "--pumps",
        choices=PUMP_BACKENDS,
        default="emulator",
        help="pump MCU: the Python emulator or the real firmware in simavr (make firmware)",
    )


def run_cli(args: argparse.Namespace) -> int:
    try:
        config = load_sections(args.config, SimServeSections)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    try:
        handle = start(
            config.sim, config.position, args.seed, args.real_time_factor, config.arm, args.pumps
        )
    except (OSError, ValueError, ConfigError, FirmwareError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    try:
        if args.paths_file:
            write_paths(args.paths_file, handle.paths)
        print(json.dumps(handle.paths), flush=True)
        print("ready", flush=True)
        while not done.wait(0.5):
            if handle.runner.error or handle.piper.error:
                print(
                    f"error: world: {handle.runner.error!r} piper: {handle.piper.error!r}",
                    file=sys.stderr,
                )
                return 1
    finally:
        handle.stop()
    return 0
