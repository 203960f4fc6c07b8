"""Timing of the simulator's physics and of the stepped closed loop (not collected by pytest).

    .venv/bin/python tests/bench_sim.py [episodes]

Prints microseconds per physics substep (free space and in contact) and per advance(8 ms),
per full stepped cycle with the camera rendering its frames, and then, for ``episodes``
seeded episodes of ``swabd sim`` (default 2), where each 8 ms cycle's time goes: the cycle's
stages, the renderer and the extractor inside them, the world's physics and the episode's
scoring, in CPU time (thread time: what the process gets on a core of its own, so a machine
shared with other work still measures the code), against the 400 us a cycle may cost at 20x
real time. Numbers, not pass/fail.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import sys
import time
import tomllib
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import swabd.control.cycle as cycle_module
from hal_sim.devices import make_devices
from hal_sim.locator import SimMouthLocator
from hal_sim.patient import nominal_patient
from hal_sim.photometric import PhotometricRenderer
from hal_sim.renderer import DriftingBackground, TactileRenderer
from hal_sim.settings import SimSettings
from hal_sim.world import SimWorld
from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.core.config import parse_section
from swabd.evaluation.simulate import Episode, EpisodeScore
from swabd.sensing.tactile import ContactExtractor
from swabd.sensing.tactile_colour import ColourContactExtractor

CONFIG = Path(__file__).resolve().parents[1] / "config.toml"


def physics() -> None:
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


@contextmanager
def _timed(
    costs: collections.Counter[str], calls: collections.Counter[str], targets: list[tuple]
) -> Iterator[None]:
    """Wrap ``(owner, method, label)`` methods to add their thread time to ``costs``."""
    clock = time.thread_time_ns
    saved = []
    for owner, name, label in targets:
        original = getattr(owner, name)
        saved.append((owner, name, original))

        def timed(*args: Any, _f: Callable = original, _label: str = label, **kw: Any) -> Any:
            t0 = clock()
            try:
                return _f(*args, **kw)
            finally:
                costs[_label] += clock() - t0
                calls[_label] += 1

        setattr(owner, name, timed)
    try:
        yield
    finally:
        for owner, name, original in reversed(saved):
            setattr(owner, name, original)


def closed_loop(episodes: int) -> None:
    """Where the stepped simulation's time goes, per 8 ms cycle (``swabd sim --jobs 1``)."""
    config = load(CONFIG)
    calibration = load_force(config)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # all of OpenCV's work on this thread, so thread time sees it
    # the cycle times its stages with perf_counter_ns: give it the thread's CPU clock
    cycle_module.time = types.SimpleNamespace(perf_counter_ns=time.thread_time_ns)  # type: ignore[assignment]
    costs: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()
    stages = np.zeros(len(cycle_module.STAGES))
    cycles, sim_s, wall_s = 0, 0.0, 0.0
    targets = [
        (Episode, "run", "episode"),
        (Episode, "__init__", "setup"),
        (TactileRenderer, "__init__", "setup: renderer noise bank"),
        (PhotometricRenderer, "__init__", "setup: renderer noise bank"),
        (SimMouthLocator, "__init__", "setup: mouth locator"),
        (SimWorld, "advance", "world physics"),
        (TactileRenderer, "render", "renderer"),
        (PhotometricRenderer, "render", "renderer"),
        (DriftingBackground, "frame", "renderer: lighting drift"),
        (TactileRenderer, "_draw_blob", "renderer: blob"),
        (PhotometricRenderer, "_draw", "renderer: blob"),
        (ContactExtractor, "_extract", "extractor"),
        (ColourContactExtractor, "_extract", "extractor"),
        (EpisodeScore, "add_cycle", "scoring"),
    ]
    try:
        with _timed(costs, calls, targets):
            for index in range(episodes):
                episode = Episode(config, calibration, 1, index)

                def on_record(record: Any, _world: Any) -> None:
                    nonlocal cycles
                    stages[:] += record.stage_ns
                    cycles += 1

                result = episode.run(on_record)
                sim_s += result.sim_time_s
                wall_s += result.wall_time_s
    finally:
        cycle_module.time = time
        cv2.setNumThreads(threads)
    cpu_s = costs["episode"] * 1e-9
    print(
        f"\nclosed loop, {episodes} episode(s) of seed 1: {sim_s:.1f} s simulated, "
        f"{wall_s:.2f} s wall (realtime factor {sim_s / wall_s:.1f}), "
        f"{cpu_s:.2f} s CPU (realtime factor {sim_s / cpu_s:.1f} on a core of its own); "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )

    def row(label: str, ns: float, per: str = "") -> None:
        print(f"  {label:34s} {ns / cycles / 1e3:7.1f} us/cycle{per}")

    def per_call(label: str) -> str:
        return f"  ({costs[label] / max(calls[label], 1) / 1e3:.0f} us x {calls[label]})"

    for name, ns in zip(cycle_module.STAGES, stages, strict=True):
        row(f"stage {name}", ns)
        if name == "sense":
            for label in ("renderer", "renderer: lighting drift", "renderer: blob"):
                row(f"  of it {label}", costs[label], per_call(label))
        if name == "perceive":
            row("  of it extractor", costs["extractor"], per_call("extractor"))
    row("world physics", costs["world physics"])
    row("scoring", costs["scoring"])
    row("episode loop, the rest", costs["episode"] - stages.sum() - costs["world physics"])
    row("total", costs["episode"], f"  (at 20x real time: {8000 / 20:.0f} us)")
    setup_ms = costs["setup"] / episodes / 1e6
    print(
        f"  episode setup {setup_ms:.0f} ms (not in the realtime factor): renderer noise bank "
        f"{costs['setup: renderer noise bank'] / episodes / 1e6:.0f} ms, mouth locator "
        f"{costs['setup: mouth locator'] / episodes / 1e6:.0f} ms"
    )


if __name__ == "__main__":
    physics()
    closed_loop(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
