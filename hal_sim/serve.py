"""``hal_sim serve``: the simulated patient and hardware in real time, behind the real protocols.

One :class:`~hal_sim.world.SimWorld` (a patient drawn from the seed) is advanced in real time
by its own thread, and every device the daemon talks to is a view of that one world:

- pumps: :class:`~hal_sim.pump_mcu.PumpMcu` on a pseudo-terminal (``pumps_port``), driving
  ``world.pumps`` (the gripper pressure seats the swab, the vacuum holds the film);
- arm: :class:`~hal_sim.piper_emulator.PiperEmulator` speaking slcan on a pseudo-terminal
  (``arm_interface = "slcan"``, ``arm_channel``), driving ``world.arm``: end-pose targets
  from the bus are queued into the world's ``ArmModel`` at the world's clock, like
  ``SimArm.command_pose`` (the bus is the transport: no extra ``command_delay_s``);
- camera: :class:`~hal_sim.camera_source.MjpegStreamServer` (``camera_source``), frames
  rendered by :class:`~hal_sim.renderer.TactileRenderer` from the world's newest capture (the
  blob truth at the camera's capture instants, ``[sim.camera] fps``), one JPEG per capture;
- mouth detection: ``GET /mouth`` (``locator_url``) ->
  ``{"point_m": [...], "axis": [...]}`` from :class:`~hal_sim.locator.SimMouthLocator`
  (truth plus the per-patient detection error), world frame; also in the paths JSON;
- truth for evaluation: ``GET /truth`` (``truth_url``; the daemon must never use it).

Time base: the world's clock is ``real_time_factor * (time.monotonic() - t0)`` seconds,
``t0`` = when the world thread started (reported as ``t0_monotonic_s`` in ``/truth``). The
world thread advances it every ``step_s`` (2 ms), at most ``max_chunk_s`` per lock hold.
The emulators keep their own protocol timing (telemetry rate, watchdog, feedback rate) on the
monotonic clock and touch the shared models only under the world's lock; they never integrate
them. Sensor noise and the MCU's vent / trip logic stay in the emulators.

Limits: one process, Python threads (world, MCU, Piper, one HTTP thread per client): on a
loaded machine the world thread can lag; it then catches up in ``max_chunk_s`` chunks (the
physics is stable at any step), it never slows the world's clock. Loopback only.
"""

from __future__ import annotations

import argparse
import contextlib
import http.server
import json
import math
import os
import signal
import socketserver
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swabd.config import Config, ConfigError, load

from .camera_source import MjpegStreamServer
from .locator import SimMouthLocator
from .patient import random_patient
from .piper_emulator import LawicelEndpoint, PiperEmulator, open_slcan_pty
from .pump_mcu import PumpMcu, open_pty_pair
from .renderer import TactileRenderer
from .world import SimWorld

HOST = "127.0.0.1"


def _floats(v: Any) -> list[float]:
    return [float(x) for x in np.asarray(v, dtype=float).ravel()]


class _WorldRunner:
    """Advances the world in real time in its own thread; keeps a few running statistics."""

    def __init__(
        self,
        world: SimWorld,
        lock: threading.RLock,
        real_time_factor: float,
        step_s: float = 0.002,
        max_chunk_s: float = 0.01,
    ) -> None:
        self.world = world
        self.lock = lock
        self.rtf = real_time_factor
        self.step_s = step_s
        self.max_chunk_s = max_chunk_s
        self.t0 = time.monotonic()
        self.max_force_n = 0.0
        self.contact_time_s = 0.0
        self.surfaces_touched: set[str] = set()
        self.max_lag_s = 0.0
        self.error = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-world", daemon=True)

    def start(self) -> None:
        self.t0 = time.monotonic()
        self._thread.start()

    def world_time(self, monotonic_s: float | None = None) -> float:
        now = time.monotonic() if monotonic_s is None else monotonic_s
        return self.rtf * (now - self.t0)

    def _run(self) -> None:
        w = self.world
        try:
            while not self._stop.wait(self.step_s):
                target = self.world_time()
                self.max_lag_s = max(self.max_lag_s, target - w.time_s)
                while w.time_s < target - 1e-9 and not self._stop.is_set():
                    with self.lock:
                        t_prev = w.time_s
                        w.advance(min(target, t_prev + self.max_chunk_s))
                        f = w.contact_force_magnitude_n
                        if f > 0.0:
                            self.contact_time_s += w.time_s - t_prev
                            self.max_force_n = max(self.max_force_n, f)
                            self.surfaces_touched.update(w.contact_surfaces)
        except Exception as exc:  # pragma: no cover - reported through /truth and stop()
            self.error = f"{type(exc).__name__}: {exc}"

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


class _Camera:
    """Frame source of the MJPEG server: one rendered image per world capture.

    Each client thread gets every capture at most once (thread-local last sequence), so a
    static scene still never repeats an image; the rendering is shared between clients."""

    def __init__(self, world: SimWorld, lock: threading.RLock, renderer: TactileRenderer):
        self._world = world
        self._lock = lock
        self._renderer = renderer
        self._render_lock = threading.Lock()
        self._seq = -1
        self._image: np.ndarray | None = None
        self._local = threading.local()
        self.rendered = 0

    def frame(self) -> np.ndarray | None:
        with self._lock:
            capture = self._world.newest_capture()
        if capture is None:
            return None
        seq, time_s, truth = capture
        if getattr(self._local, "seq", None) == seq:
            return None
        self._local.seq = seq
        with self._render_lock:
            if self._seq != seq:
                self._image = self._renderer.render(truth, time_s)
                self._seq = seq
                self.rendered += 1
            return self._image


class _InfoServer:
    """``GET /mouth``, ``/truth``, ``/paths`` as JSON on the loopback interface."""

    def __init__(self, routes: dict[str, Any]) -> None:
        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                route = routes.get(self.path.split("?", 1)[0])
                if route is None:
                    self.send_error(404, "unknown path")
                    return
                try:
                    body = json.dumps(route()).encode()
                except Exception as exc:  # pragma: no cover - a bug, reported to the client
                    self.send_error(500, f"{type(exc).__name__}: {exc}")
                    return
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass

        self._httpd = socketserver.ThreadingTCPServer((HOST, 0), Handler)
        self._httpd.daemon_threads = True
        self.base_url = f"http://{HOST}:{self._httpd.server_address[1]}"
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, name="sim-info-http", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=2.0)


@dataclass
class ServeHandle:
    """A running ``hal_sim serve``: ``paths`` for the daemon, truth for tests, ``stop()``."""

    paths: dict[str, Any]
    world: SimWorld
    lock: threading.RLock
    runner: _WorldRunner
    mcu: PumpMcu
    piper: PiperEmulator
    camera: _Camera
    locator: SimMouthLocator
    _closers: list[Any] = field(default_factory=list, repr=False)
    _stopped: bool = False

    def world_time(self) -> float:
        return self.runner.world_time()

    def truth(self) -> dict[str, Any]:
        """Phase-independent world state (evaluation only; what ``/truth`` serves)."""
        w, r = self.world, self.runner
        with self.lock:
            blob = w.blob_truth()
            arm, pumps = w.arm, w.pumps
            truth = {
                "time_s": w.time_s,
                "t0_monotonic_s": r.t0,
                "real_time_factor": r.rtf,
                "contact_force_n": w.contact_force_magnitude_n,
                "contact_force_tool_n": _floats(w.contact_force_tool_n),
                "in_contact": w.in_contact,
                "contact_surfaces": list(w.contact_surfaces),
                "penetration_m": w.penetration_m,
                "swab_seated": w.swab_seated,
                "tip_position_world_m": _floats(w.tip_position_world_m),
                "tcp_position_world_m": _floats(arm.position),
                "tcp_rotvec_rad": _floats(arm.rotvec),
                "arm_enabled": bool(arm.enabled),
                "arm_workspace_clamped": bool(arm.workspace_clamped),
                "gripper_kpa": pumps.gripper_kpa,
                "sensor_kpa": pumps.sensor_kpa,
                "gripper_setpoint_kpa": pumps.gripper_setpoint_kpa,
                "sensor_setpoint_kpa": pumps.sensor_setpoint_kpa,
                "blob": None if blob is None else [blob.x_px, blob.y_px, blob.r_px],
                "contact_nonconverged": w.contact_nonconverged,
                "max_contact_force_n": r.max_force_n,
                "contact_time_s": r.contact_time_s,
                "surfaces_touched": sorted(r.surfaces_touched),
                "world_max_lag_s": r.max_lag_s,
                "world_error": r.error,
            }
        mouth = w.mouth_pose_world()
        truth["mouth_true"] = {
            "point_m": _floats(mouth.position_m),
            "axis": _floats(mouth.insertion_axis),
        }
        truth["frames_rendered"] = self.camera.rendered
        truth["mcu"] = self.mcu.stats()
        truth["piper"] = dict(self.piper.counts, error=self.piper.error)
        return truth

    def stop(self) -> None:
        """Stop every server and thread, close the pseudo-terminals (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        for close in reversed(self._closers):
            with contextlib.suppress(Exception):
                close()

    def __enter__(self) -> ServeHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def mouth_detection(locator: SimMouthLocator) -> dict[str, list[float]]:
    """The detection the simulated locator reports (truth + its per-patient error)."""
    return {
        "point_m": _floats(locator.true_point_m + locator.position_error_m),
        "axis": _floats(locator.detected_axis),
    }


def start_serve(config: Config, seed: int = 0, real_time_factor: float = 1.0) -> ServeHandle:
    """Start everything (see the module docstring); ``config`` needs its ``sim`` section.

    The patient, world, renderer and locator are drawn from ``default_rng([seed, 0])`` in the
    same order as episode 0 of ``swabd simulate --seed seed``: the same patient."""
    if not (math.isfinite(real_time_factor) and real_time_factor > 0.0):
        raise ValueError(f"real_time_factor = {real_time_factor}: must be > 0")
    sim = config.sim
    rng = np.random.default_rng([seed, 0])
    patient = random_patient(sim, rng)
    world = SimWorld(sim, patient, rng)
    renderer = TactileRenderer(sim.renderer, rng)
    locator = SimMouthLocator(world, sim.locator, rng)
    lock = threading.RLock()
    runner = _WorldRunner(world, lock, real_time_factor)
    closers: list[Any] = []

    def model_time() -> float:
        return world.time_s

    try:
        pump_path, pump_fd = open_pty_pair()
        mcu = PumpMcu.from_sim(
            sim, pump_fd, seed=seed, model=world.pumps, lock=lock, model_time=model_time
        )
        closers.append(mcu.close)
        slcan = open_slcan_pty()
        closers.append(slcan.close)
        endpoint = LawicelEndpoint(slcan)
        closers.append(endpoint.shutdown)
        piper = PiperEmulator(
            sim.arm, endpoint, seed=seed, model=world.arm, lock=lock, model_time=model_time
        )
        closers.append(piper.stop)
        camera = _Camera(world, lock, renderer)
        # Poll at 4x the camera rate; a poll without a new capture sends nothing, so frames
        # leave within a quarter period of their availability, one per capture.
        stream = MjpegStreamServer(camera.frame, 4.0 * sim.camera.fps, host=HOST)
        closers.append(stream.close)
        mouth = mouth_detection(locator)
        handle = ServeHandle(
            paths={},
            world=world,
            lock=lock,
            runner=runner,
            mcu=mcu,
            piper=piper,
            camera=camera,
            locator=locator,
            _closers=closers,
        )
        info = _InfoServer(
            {
                "/mouth": lambda: mouth,
                "/truth": handle.truth,
                "/paths": lambda: handle.paths,
            }
        )
        closers.append(info.close)
        handle.paths.update(
            {
                "pumps_port": pump_path,
                "arm_interface": "slcan",
                "arm_channel": slcan.device,
                "camera_source": stream.url,
                "locator_url": f"{info.base_url}/mouth",
                "truth_url": f"{info.base_url}/truth",
                "mouth": mouth,
                "seed": seed,
                "real_time_factor": real_time_factor,
                "pid": os.getpid(),
            }
        )
        runner.start()
        closers.append(runner.stop)  # stopped first: nothing moves while servers close
        mcu.start()
        piper.start()
    except BaseException:
        for close in reversed(closers):
            with contextlib.suppress(Exception):
                close()
        raise
    return handle


def write_paths(path: str | Path, paths: dict[str, Any]) -> None:
    """Write the paths JSON atomically (a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(paths, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def serve_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hal_sim serve",
        description="Simulated patient, pumps, arm, camera and mouth detection in real time.",
    )
    parser.add_argument("--config", required=True, help="config.toml (its [sim] section)")
    parser.add_argument("--seed", type=int, default=0, help="patient and noise seed")
    parser.add_argument("--paths-file", help="also write the device paths JSON here")
    parser.add_argument(
        "--real-time-factor", type=float, default=1.0, help="world seconds per wall second"
    )
    args = parser.parse_args(argv)
    try:
        config = load(args.config, sections=("sim",))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    try:
        handle = start_serve(config, args.seed, args.real_time_factor)
    except (OSError, ValueError, ConfigError) as exc:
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
