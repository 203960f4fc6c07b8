"""The simulated patient and hardware in real time, behind the real protocols.

:func:`start_serve` starts it in this process; ``swabd sim-serve`` (:mod:`swabd.app.sim_serve`,
the composition root: it gives the daemon's mouth detection, which hal_sim does not import) runs
it as a process for the daemon (``swabd loopback``, ``swabd soak``).

One :class:`~hal_sim.world.SimWorld` (a patient drawn from the seed) is advanced in real time
by its own thread, and every device the daemon talks to is a view of that one world:

- pumps: :class:`~hal_sim.pump_mcu.PumpMcu` on a pseudo-terminal (``pumps_port``), driving
  ``world.pumps`` (the gripper pressure seats the swab, the vacuum holds the film);
- arm: :class:`~hal_sim.piper_emulator.PiperEmulator` speaking slcan on a pseudo-terminal
  (``arm_interface = "slcan"``, ``arm_channel``), driving ``world.arm``: end-pose targets
  from the bus are queued into the world's ``ArmModel`` at the world's clock plus the
  controller's delay (``hal_sim.piper_controller.PiperController``, the stepped simulation's
  controller too; the bus is the transport: no ``command_delay_s``, no adapter latency);
- camera: :class:`~hal_sim.camera_source.MjpegStreamServer` (``camera_source``), frames
  rendered by the configured image model (:func:`~hal_sim.photometric.make_renderer`) from the
  world's newest capture (the blob truth at the camera's capture instants, ``[sim.camera]
  fps``), one JPEG per capture;
- mouth detection: ``GET /mouth`` (``locator_url``) ->
  ``{"point_m": [...], "axis": [...]}`` from a :class:`~hal_sim.locator.SimMouthLocator`
  made by the caller's factory (swabd's detector on RGB-D frames of the face rendered when the
  episode starts), world frame; also in the paths JSON;
- truth for evaluation: ``GET /truth`` (``truth_url``) and ``GET /trace`` (``trace_url``, below);
  the daemon must never use either;
- the next patient: ``POST /episode`` (``episode_url``; optional JSON body ``{"index": i,
  "evacuate": false}``) builds the world for patient ``i`` (default: the next one) while the swab
  is out of the mouth, see :meth:`ServeHandle.new_episode` (``swabd soak`` uses it between
  samplings; ``evacuate``: the patient has withdrawn from a swab left in the mouth).

Trace (``GET /trace``, evaluation only): bounded tables of the current episode, filled by the
world thread after every physics chunk (``force``: ``world_time_s``, ``wall_monotonic_s`` when
it was computed, the true contact force magnitude and its tool-frame vector) and by the camera
when it renders a capture (``frames``: ``served_monotonic_s`` right after rendering, the
capture's world time and sequence, the rendered blob truth ``x, y, r`` px or NaN for a bare
film), and by the Piper emulator for each feedback tick it ran more than a feedback period late
(``arm_late``: ``monotonic_s``, ``late_s``; a stall of its thread, so its commands were applied
late too: what the soak attributes an arm fault to). A world time maps to CLOCK_MONOTONIC as
``t0_monotonic_s + world_time_s / real_time_factor``: the clock of the daemon's cycle records,
so the two can be joined. Each table is a fixed-size ring (:data:`TRACE_FORCE_ROWS`,
:data:`TRACE_FRAME_ROWS`, :data:`TRACE_ARM_LATE_ROWS`; the oldest rows go first, ``written``
counts all); it is sent as base64 little-endian float64, row-major (encoding ~1 MB as JSON
numbers would hold the GIL for tens of ms), see :func:`decode_table`.

Time base: the world's clock is ``real_time_factor * (time.monotonic() - t0)`` seconds,
``t0`` = when the world thread started (reported as ``t0_monotonic_s`` in ``/truth``). The
world thread advances it every ``[sim.serve] world_step_s``, at most ``max_chunk_s`` per lock
hold. The emulators keep their own protocol timing (telemetry rate, watchdog, feedback rate) on
the monotonic clock and touch the shared models only under the world's lock; they never
integrate them. Sensor noise and the MCU's vent / trip logic stay in the emulators.

Limits: one process, Python threads (world, MCU, Piper, one HTTP thread per client): on a
loaded machine the world thread can lag; it then catches up in ``max_chunk_s`` chunks (the
physics is stable at any step), it never slows the world's clock. Loopback only.
"""

from __future__ import annotations

import base64
import contextlib
import http.server
import json
import math
import os
import socketserver
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .camera_source import MjpegStreamServer
from .locator import SimMouthLocator
from .patient import random_patient
from .photometric import Renderer, make_renderer
from .piper_emulator import LawicelEndpoint, PiperEmulator, open_slcan_pty
from .pump_firmware import FirmwarePumps, HarnessPumpModel
from .pump_mcu import PumpMcu, open_pty_pair
from .settings import ServeSettings, SimSettings
from .swab import random_swab
from .world import SimWorld

HOST = "127.0.0.1"
#: ``start_serve(pumps=...)``: the Python emulator, or the real firmware in simavr
PUMP_BACKENDS = ("emulator", "firmware")
#: ~4.5 min of world chunks at ~2 ms (6 columns: 6.3 MB) and of 60 fps frames (6 columns)
TRACE_FORCE_ROWS = 1 << 17
TRACE_FRAME_ROWS = 1 << 14
#: the Piper emulator's late feedback ticks (only late ones: a stall of its thread)
TRACE_ARM_LATE_ROWS = 1 << 12
ARM_LATE_COLUMNS = ("monotonic_s", "late_s")
FORCE_COLUMNS = ("world_time_s", "wall_monotonic_s", "force_n", "fx_n", "fy_n", "fz_n")
FRAME_COLUMNS = ("served_monotonic_s", "capture_world_time_s", "sequence", "x_px", "y_px", "r_px")

#: an episode's mouth locator for its world, from the episode's generator (drawn from after the
#: world): the caller's, since the detection it runs is swabd's (the frame type is the detection's)
LocatorFactory = Callable[[SimWorld, np.random.Generator], SimMouthLocator[Any]]


def _floats(v: Any) -> list[float]:
    return [float(x) for x in np.asarray(v, dtype=float).ravel()]


class _Ring:
    """A fixed-size table of float rows, the oldest overwritten: bounded memory for any run."""

    def __init__(self, rows: int, columns: tuple[str, ...]) -> None:
        self.columns = columns
        self._data = np.full((rows, len(columns)), np.nan)
        self._written = 0
        self._lock = threading.Lock()

    def append(self, *values: float) -> None:
        with self._lock:
            self._data[self._written % len(self._data)] = values
            self._written += 1

    def clear(self) -> None:
        with self._lock:
            self._written = 0

    def as_json(self) -> dict[str, Any]:
        """The rows in order, base64 little-endian float64 (see :func:`decode_table`)."""
        with self._lock:
            n, size = self._written, len(self._data)
            if n <= size:
                rows = self._data[:n].copy()
            else:
                i = n % size
                rows = np.concatenate((self._data[i:], self._data[:i]))
        return {
            "columns": list(self.columns),
            "rows": len(rows),
            "written": n,
            "dtype": "<f8",
            "data_b64": base64.b64encode(rows.astype("<f8").tobytes()).decode("ascii"),
        }


def decode_table(table: dict[str, Any]) -> dict[str, np.ndarray]:
    """One ``/trace`` table as ``{column: array}`` (ValueError if malformed)."""
    try:
        columns = [str(c) for c in table["columns"]]
        data = np.frombuffer(base64.b64decode(table["data_b64"]), dtype="<f8")
        rows = data.reshape(int(table["rows"]), len(columns))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"trace: malformed table ({exc})") from None
    return {name: rows[:, i].copy() for i, name in enumerate(columns)}


class _WorldRunner:
    """Advances the world in real time in its own thread; keeps a few running statistics and
    the force trace. :meth:`begin` swaps in the next episode's world (clock restarted)."""

    def __init__(
        self,
        world: SimWorld,
        lock: threading.RLock,
        real_time_factor: float,
        settings: ServeSettings,
    ) -> None:
        self.world = world
        self.lock = lock
        self.rtf = real_time_factor
        self.step_s = settings.world_step_s
        self.max_chunk_s = settings.max_chunk_s
        self.t0 = time.monotonic()
        self.max_force_n = 0.0
        self.contact_time_s = 0.0
        self.surfaces_touched: set[str] = set()
        self.max_lag_s = 0.0
        self.error = ""
        self.trace = _Ring(TRACE_FORCE_ROWS, FORCE_COLUMNS)
        self._epoch = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-world", daemon=True)

    def start(self) -> None:
        self.t0 = time.monotonic()
        self._thread.start()

    def world_time(self, monotonic_s: float | None = None) -> float:
        now = time.monotonic() if monotonic_s is None else monotonic_s
        return self.rtf * (now - self.t0)

    def begin(self, world: SimWorld) -> None:
        """The next episode's world, its clock from 0 now (call with the lock held)."""
        self.world = world
        self._epoch += 1
        self.t0 = time.monotonic()
        self.max_force_n = self.contact_time_s = self.max_lag_s = 0.0
        self.surfaces_touched = set()
        self.trace.clear()

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.step_s):
                self._catch_up()
        except Exception as exc:  # pragma: no cover - reported through /truth and stop()
            self.error = f"{type(exc).__name__}: {exc}"

    def _catch_up(self) -> None:
        """Advance to the clock as read at the wake-up, in ``max_chunk_s`` pieces, one lock
        hold each; a new episode (:meth:`begin`) in between ends it (its clock starts anew)."""
        with self.lock:
            epoch, target = self._epoch, self.world_time()
            self.max_lag_s = max(self.max_lag_s, target - self.world.time_s)
        while not self._stop.is_set():
            with self.lock:
                w = self.world
                if self._epoch != epoch or w.time_s >= target - 1e-9:
                    return
                t_prev = w.time_s
                w.advance(min(target, t_prev + self.max_chunk_s))
                f = w.contact_force_magnitude_n
                if f > 0.0:
                    self.contact_time_s += w.time_s - t_prev
                    self.max_force_n = max(self.max_force_n, f)
                    self.surfaces_touched.update(w.contact_surfaces)
                fx, fy, fz = w.contact_force_tool_n
                self.trace.append(w.time_s, time.monotonic(), f, fx, fy, fz)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


class _Camera:
    """Frame source of the MJPEG server: one rendered image per world capture.

    Each client thread gets every capture at most once (thread-local last sequence), so a
    static scene still never repeats an image; the rendering is shared between clients. The
    renderer (the sensor's film, lighting and camera noise: hardware) is kept across episodes;
    every rendered capture goes into the frame trace with its blob truth."""

    def __init__(self, world: SimWorld, lock: threading.RLock, renderer: Renderer):
        self._world = world
        self._lock = lock
        self._renderer = renderer
        self._render_lock = threading.Lock()
        self._epoch = 0  # bumped per episode: capture sequences restart with a new world
        self._key: tuple[int, int] = (-1, -1)
        self._image: np.ndarray | None = None
        self._local = threading.local()
        self.rendered = 0
        self.trace = _Ring(TRACE_FRAME_ROWS, FRAME_COLUMNS)

    def set_world(self, world: SimWorld) -> None:
        """The next episode's world (call with the world lock held)."""
        self._world = world
        self._epoch += 1
        self.trace.clear()

    def frame(self) -> np.ndarray | None:
        with self._lock:
            capture = self._world.newest_capture()
            epoch = self._epoch
        if capture is None:
            return None
        seq, time_s, truth, _ = capture
        key = (epoch, seq)
        if getattr(self._local, "key", None) == key:
            return None
        self._local.key = key
        with self._render_lock:
            if self._key != key:
                self._image = self._renderer.render(truth, time_s)
                self._key = key
                self.rendered += 1
                x, y, r = (math.nan,) * 3 if truth is None else (truth.x_px, truth.y_px, truth.r_px)
                self.trace.append(time.monotonic(), time_s, seq, x, y, r)
            return self._image


class EpisodeError(Exception):
    """``POST /episode`` refused (HTTP 409, one line)."""


class SwabInMouthError(EpisodeError):
    """Refused because the swab may be in the mouth: the reply says so in a field of its own
    (``swab_in_mouth``), so a client never reads it from the message."""


class _InfoServer:
    """``GET /mouth``, ``/truth``, ``/trace``, ``/paths`` and ``POST /episode`` as JSON on the
    loopback interface. A POST route takes the request's JSON object (``{}`` when empty)."""

    def __init__(
        self,
        routes: dict[str, Callable[[], object]],
        post_routes: dict[str, Callable[[dict[str, Any]], object]],
    ) -> None:
        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                route = routes.get(self.path.split("?", 1)[0])
                if route is None:
                    self.send_error(404, "unknown path")
                    return
                self._answer(route)

            def do_POST(self) -> None:
                route = post_routes.get(self.path.split("?", 1)[0])
                if route is None:
                    self.send_error(404, "unknown path")
                    return
                try:
                    length = int(self.headers.get("Content-Length") or 0)
                    raw = self.rfile.read(min(max(length, 0), 4096)) if length else b""
                    request = json.loads(raw) if raw.strip() else {}
                    if not isinstance(request, dict):
                        raise ValueError("body must be a JSON object")
                except ValueError as exc:
                    self._send(400, {"ok": False, "error": f"bad request: {exc}"})
                    return
                self._answer(lambda: route(request))

            def _answer(self, route: Callable[[], object]) -> None:
                try:
                    self._send(200, route())
                except (EpisodeError, ValueError) as exc:
                    in_mouth = isinstance(exc, SwabInMouthError)
                    self._send(409, {"ok": False, "error": str(exc), "swab_in_mouth": in_mouth})
                except Exception as exc:  # pragma: no cover - a bug, reported to the client
                    self.send_error(500, f"{type(exc).__name__}: {exc}")

            def _send(self, code: int, payload: object) -> None:
                body = json.dumps(payload).encode()
                self.send_response(code)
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
    """A running serve: ``paths`` for the daemon, truth for tests, ``stop()``."""

    paths: dict[str, Any]
    world: SimWorld
    lock: threading.RLock
    runner: _WorldRunner
    mcu: PumpMcu | FirmwarePumps
    piper: PiperEmulator
    camera: _Camera
    arm_late: _Ring  # the emulator's late feedback ticks (monotonic), for /trace
    locator: SimMouthLocator[Any]
    sim: SimSettings
    make_locator: LocatorFactory
    seed: int = 0
    episode: int = 0
    mouth: dict[str, list[float]] = field(default_factory=dict)
    _closers: list[Any] = field(default_factory=list, repr=False)
    _stopped: bool = False
    _episode_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def world_time(self) -> float:
        return self.runner.world_time()

    def trace(self) -> dict[str, Any]:
        """The current episode's force and frame trace (what ``/trace`` serves)."""
        with self.lock:
            r = self.runner
            head = {
                "episode": self.episode,
                "seed": self.seed,
                "t0_monotonic_s": r.t0,
                "real_time_factor": r.rtf,
            }
        return {
            **head,
            "force": r.trace.as_json(),
            "frames": self.camera.trace.as_json(),
            "arm_late": self.arm_late.as_json(),
        }

    def new_episode(self, index: int | None = None, evacuate: bool = False) -> dict[str, Any]:
        """Seat patient ``index`` (default: the next): the patient and world of ``swabd sim
        --seed S`` episode ``index`` (``default_rng([S, index])``), its mouth detection drawn
        next from the same generator. The pump circuits carry over (hardware: the MCU keeps
        driving the same model); the arm model is new, at home with its motors off (as after
        a power cycle: poses are ignored until the host enables it again); the renderer (the
        sensor) is kept. Refused (:class:`EpisodeError`) unless the true tip is in front of
        the lips and touching nothing: a patient is never swapped around a swab, unless
        ``evacuate`` says the patient has withdrawn from it first (what the operator does after
        a stop with the swab in the mouth, docs/daemon.md)."""
        sim = self.sim
        if index is not None and (isinstance(index, bool) or not isinstance(index, int)):
            raise EpisodeError(f"episode index {index!r}: must be an integer")
        if not isinstance(evacuate, bool):
            raise EpisodeError(f"evacuate {evacuate!r}: must be true or false")
        with self._episode_lock:
            index = self.episode + 1 if index is None else index
            if index < 0:
                raise EpisodeError(f"episode index {index}: must be >= 0")
            with self.lock:
                w = self.world
                mouth = w.mouth_pose_world()
                depth_m = float(
                    np.dot(w.tip_position_world_m - mouth.position_m, mouth.insertion_axis)
                )
                touching = w.in_contact
            if (touching or depth_m > 0.0) and not evacuate:
                raise SwabInMouthError(
                    f"the swab is in the mouth (tip {depth_m * 1e3:.0f} mm beyond the lips"
                    f"{', in contact' if touching else ''}): retract it first"
                )
            rng = np.random.default_rng([self.seed, index])
            patient = random_patient(sim, rng)
            world = SimWorld(sim, patient, rng, random_swab(sim, rng))
            locator = self.make_locator(world, rng)
            with self.lock:
                old = self.world
                old.pumps.step(old.time_s, 0.0)  # apply queued setpoints before the clock resets
                world.pumps = old.pumps
                self.piper.model = world.arm
                self.runner.begin(world)
                self.camera.set_world(world)
                self.world, self.locator, self.episode = world, locator, index
                self.mouth = mouth_detection(locator, sim.serve.mouth_max_frames)
                self.paths["mouth"] = self.mouth
        return {"ok": True, "episode": index, "seed": self.seed, "mouth": self.mouth}

    def truth(self) -> dict[str, Any]:
        """Phase-independent world state (evaluation only; what ``/truth`` serves)."""
        r = self.runner
        with self.lock:
            w = self.world
            blob = w.blob_truth()
            arm, pumps = w.arm, w.pumps
            truth = {
                "episode": self.episode,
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


def mouth_detection(locator: SimMouthLocator[Any], max_frames: int) -> dict[str, list[float]]:
    """The locator's detection from RGB-D frames rendered at the episode's start (swabd's
    detector on the rendered face, world frame); ``{}`` if it found none in ``max_frames``."""
    pose = locator.detect_now(max_frames)
    if pose is None:
        return {}
    return {"point_m": _floats(pose.point_m), "axis": _floats(pose.axis)}


def start_serve(
    sim: SimSettings,
    make_locator: LocatorFactory,
    seed: int,
    real_time_factor: float,
    tcp_limits: tuple[float, float],
    pumps: str = "emulator",
) -> ServeHandle:
    """Start everything (see the module docstring); ``make_locator`` makes each episode's
    mouth locator; ``tcp_limits``: the arm's TCP speed and acceleration at speed_percent 100
    ([arm] tcp_max_speed_mps, tcp_max_accel_mps2). ``pumps``: ``"emulator"`` (the Python
    emulator drives ``world.pumps``) or ``"firmware"`` (the real firmware in simavr,
    :mod:`hal_sim.pump_firmware`: its pneumatic model's pressures are written into
    ``world.pumps``, which then never integrates itself).

    The patient, swab, world, renderer and locator are drawn from ``default_rng([seed, 0])`` in
    the same order as episode 0 of ``swabd sim --seed seed``: the same patient and swab."""
    if not (math.isfinite(real_time_factor) and real_time_factor > 0.0):
        raise ValueError(f"real_time_factor = {real_time_factor}: must be > 0")
    if pumps not in PUMP_BACKENDS:
        raise ValueError(f"pumps = {pumps!r}: one of {', '.join(PUMP_BACKENDS)}")
    if pumps == "firmware" and real_time_factor != 1.0:
        raise ValueError("pumps = 'firmware' runs the MCU in real time: real_time_factor must be 1")
    rng = np.random.default_rng([seed, 0])
    patient = random_patient(sim, rng)
    world = SimWorld(sim, patient, rng, random_swab(sim, rng))
    renderer = make_renderer(sim.renderer, rng)
    locator = make_locator(world, rng)
    lock = threading.RLock()
    runner = _WorldRunner(world, lock, real_time_factor, sim.serve)
    closers: list[Any] = []

    def model_time() -> float:
        return runner.world.time_s  # the current episode's world (new_episode swaps it)

    try:
        mcu: PumpMcu | FirmwarePumps
        if pumps == "firmware":
            world.pumps = HarnessPumpModel(sim.pumps)
            mcu = FirmwarePumps(
                sim.pumps, sim.pump_mcu, sim.pump_firmware, seed=seed, model=world.pumps, lock=lock
            )
            pump_path = mcu.path
        else:
            pump_path, pump_fd = open_pty_pair()
            mcu = PumpMcu(
                sim.pumps,
                sim.pump_mcu,
                pump_fd,
                seed=seed,
                model=world.pumps,
                lock=lock,
                model_time=model_time,
            )
        closers.append(mcu.close)
        slcan = open_slcan_pty()
        closers.append(slcan.close)
        endpoint = LawicelEndpoint(slcan)
        closers.append(endpoint.shutdown)
        arm_late = _Ring(TRACE_ARM_LATE_ROWS, ARM_LATE_COLUMNS)
        piper = PiperEmulator(
            sim.arm,
            endpoint,
            seed=seed,
            physics_dt_s=sim.physics_dt_s,
            tcp_limits=tcp_limits,
            model=world.arm,
            lock=lock,
            model_time=model_time,
            on_late=arm_late.append,
            world_clock=runner.world_time,
        )
        closers.append(piper.stop)
        camera = _Camera(world, lock, renderer)
        # Poll at 4x the camera rate; a poll without a new capture sends nothing, so frames
        # leave within a quarter period of their availability, one per capture.
        stream = MjpegStreamServer(
            camera.frame, 4.0 * sim.camera.fps, sim.serve.stream_jpeg_quality, host=HOST
        )
        closers.append(stream.close)
        handle = ServeHandle(
            paths={},
            world=world,
            lock=lock,
            runner=runner,
            mcu=mcu,
            piper=piper,
            camera=camera,
            arm_late=arm_late,
            locator=locator,
            sim=sim,
            make_locator=make_locator,
            seed=seed,
            mouth=mouth_detection(locator, sim.serve.mouth_max_frames),
            _closers=closers,
        )
        info = _InfoServer(
            {
                "/mouth": lambda: handle.mouth,
                "/truth": handle.truth,
                "/trace": handle.trace,
                "/paths": lambda: handle.paths,
            },
            {
                "/episode": lambda request: handle.new_episode(
                    request.get("index"), request.get("evacuate", False)
                )
            },
        )
        closers.append(info.close)
        handle.paths.update(
            {
                "pumps_port": pump_path,
                "pumps_backend": pumps,
                "arm_interface": "slcan",
                "arm_channel": slcan.device,
                "camera_source": stream.url,
                "locator_url": f"{info.base_url}/mouth",
                "truth_url": f"{info.base_url}/truth",
                "trace_url": f"{info.base_url}/trace",
                "episode_url": f"{info.base_url}/episode",
                "mouth": handle.mouth,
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
