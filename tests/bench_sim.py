"""Timing of the simulator's physics (not collected by pytest: run it directly).

    .venv/bin/python tests/bench_sim.py

Prints microseconds per physics substep (free space and in contact) and per advance(8 ms),
and per full stepped cycle with the camera rendering its frames. Numbers, not pass/fail.
"""

from __future__ import annotations

import dataclasses
import time
import tomllib
from pathlib import Path

import numpy as np

from hal_sim.devices import make_devices
from hal_sim.patient import nominal_patient
from hal_sim.settings import SimSettings
from hal_sim.world import SimWorld
from swabd.core.config import parse_section

CONFIG = Path(__file__).resolve().parents[1] / "config.toml"


def main() -> None:
    raw = tomllib.loads(CONFIG.read_text(encoding="utf-8"))
    settings = parse_section(SimSettings, raw["sim"], "sim")
    patient = dataclasses.replace(nominal_patient(settings), stiffness_factor=2.0)
    world = SimWorld(settings, patient, np.random.default_rng(1))
    devices = make_devices(world, np.random.default_rng(2))
    for device in (devices.arm, devices.pumps, devices.camera):
        device.open()
        device.activate()
    devices.arm.enable()
    devices.pumps.set_pressures(19.0, -5.0)
    world.advance(3.0)
    dt = settings.physics_dt_s
    substeps_per_cycle = round(0.008 / dt)

    def run(label: str, cycles: int, velocity: np.ndarray, render: bool) -> None:
        t0 = time.perf_counter()
        for _ in range(cycles):
            world.advance(world.time_s + 0.008)
            devices.arm.command_velocity(velocity)
            devices.arm.state()
            devices.pumps.state()
            if render:
                devices.camera.latest()
        us = (time.perf_counter() - t0) * 1e6 / cycles
        print(
            f"{label:34s} {us / substeps_per_cycle:7.1f} us/substep  {us:7.1f} us/advance(8 ms)"
            f"  in_contact={world.in_contact}"
        )

    run("free space", 500, np.zeros(3), False)
    # drive into the posterior wall, then hold and slide along it
    while world.contact_force_magnitude_n < 0.2:
        world.advance(world.time_s + 0.008)
        devices.arm.command_velocity(np.array((0.01, 0.0, 0.0)))
    run("contact, holding", 500, np.zeros(3), False)
    run("contact, sliding 10 mm/s", 500, np.array((0.0, 0.0, 0.01)), False)
    t0 = time.perf_counter()
    cycles = 1250
    for _ in range(cycles):
        world.advance(world.time_s + 0.008)
        devices.arm.command_velocity(np.array((0.0, 0.0, -0.01 if world.time_s % 2 < 1 else 0.01)))
        devices.arm.state()
        devices.pumps.state()
        devices.camera.latest()
    wall = time.perf_counter() - t0
    sim = cycles * 0.008
    print(
        f"with rendering ({settings.camera.fps:.0f} fps, 125 Hz cycle): "
        f"{wall * 1e6 / cycles:7.1f} us/cycle, {sim / wall:5.1f}x real time (sim only, no core)"
    )
    print(f"contact Newton non-converged substeps: {world.contact_nonconverged}")


if __name__ == "__main__":
    main()
