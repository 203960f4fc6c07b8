"""`swabd calibrate reference|force|grip`: the subcommands' arguments and the commands.

Each command builds what it measures with (the simulated bench and rigs of ``hal_sim``, or the
configured drivers of :mod:`swabd.app.devices`, run through their lifecycle), runs the procedure
of ``swabd.calibration`` on it, writes the file and prints one summary line; the procedures
themselves see only the hal Protocols.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from drivers.gauge import SerialGauge, compile_pattern, parse_gauge_line
from hal_sim.rig import CalibrationRig, GripRig, SensorBench
from swabd.app.devices import make_camera, make_pumps, read_devices_file
from swabd.app.registry import Config
from swabd.calibration.common import Progress, config_relative, provenance, write_atomic
from swabd.calibration.files import force_file, load_force
from swabd.calibration.force_collect import Collection, Gauge, Step
from swabd.calibration.force_fit import (
    CalibrationReport,
    RigSession,
    SampleSet,
    fit_and_validate,
    print_report,
    read_samples,
    refusal,
    write_samples,
)
from swabd.calibration.grip import GripCalibration, NotCentredError, centre_swab
from swabd.calibration.reference import (
    CalibratedReference,
    CaptureError,
    CaptureReport,
    Clock,
    WallClock,
    capture_reference,
)
from swabd.core.errors import DataError
from swabd.core.hal import Camera, Lifecycle, Pumps, TactileFrame
from swabd.sensing.force import AXES
from swabd.sensing.tactile import ReferenceFrame


def add_parser(sub, add_config: Callable[[argparse.ArgumentParser], None]) -> None:
    cal = sub.add_parser("calibrate", help="calibration tools: reference, force, grip")
    tools = cal.add_subparsers(
        dest="calibrate_command", required=True, metavar="{reference,force,grip}"
    )

    ref = tools.add_parser("reference", help="capture the bare-film reference once settled")
    add_config(ref)
    where = ref.add_mutually_exclusive_group()
    where.add_argument("--sim", action="store_true", help="the simulated pumps and camera")
    where.add_argument("--devices", help="device paths from `swabd sim-serve` (JSON file)")
    ref.add_argument("--seed", type=int, default=1, help="--sim: bench seed (default 1)")
    ref.add_argument("--out", help="output .npz (default: [calibration] reference_file)")
    ref.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    force = tools.add_parser("force", help="fit the offset -> force model (docs/calibration.md)")
    add_config(force)
    what = force.add_mutually_exclusive_group(required=True)
    what.add_argument("--samples", metavar="CSV", help="fit these gauge readings")
    what.add_argument("--collect-sim", metavar="CSV", help="write 160 simulated rig readings")
    what.add_argument("--sim", action="store_true", help="collect on the simulated rig and fit")
    what.add_argument(
        "--collect",
        metavar="CSV",
        help="guide the gauge procedure on the device, write the readings to CSV, then fit",
    )
    force.add_argument(
        "--rig",
        choices=("device", "sim"),
        default="device",
        help="--collect: the configured camera and pumps (default), or the simulated rig",
    )
    force.add_argument("--devices", help="--collect: device paths from `swabd sim-serve`")
    force.add_argument("--holdout", metavar="CSV", help="judge the fit on these (else k-fold)")
    force.add_argument("--seed", type=int, default=7, help="simulated rig seed (default 7)")
    force.add_argument("--out", help="output JSON (default: [force] calibration_file)")
    force.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    grip = tools.add_parser("grip", help="centre the swab in the gripper from the tactile image")
    add_config(grip)
    grip.add_argument("--sim", action="store_true", help="the simulated grip rig")
    grip.add_argument("--seed", type=int, default=1, help="--sim: rig seed (default 1)")
    grip.add_argument("--out", help="output JSON (default: [calibration] grip_file)")
    grip.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _out(config: Config, given: str | None, configured: str, key: str) -> Path:
    if given:
        return Path(given)
    if not configured:
        raise DataError(f"{key} is empty: give --out")
    return config_relative(config, configured)


def run_cli(config: Config, args: argparse.Namespace) -> int:
    command = args.calibrate_command
    progress = Progress(f"calibrate {command}", args.quiet)
    if command == "force":
        if args.holdout and not args.samples:
            raise DataError("--holdout needs --samples (--sim judges on its own readings)")
        if args.collect:
            return collect_force(config, args, progress)
        return calibrate_force(
            config,
            samples=args.samples,
            holdout=args.holdout,
            collect_sim=args.collect_sim,
            sim=args.sim,
            seed=args.seed,
            out=args.out,
            progress=progress,
        )
    if command == "reference":
        out = _out(
            config, args.out, config.calibration.reference_file, "[calibration] reference_file"
        )
        try:
            return calibrate_reference(
                config,
                sim=args.sim,
                seed=args.seed,
                devices_file=args.devices,
                out=out,
                progress=progress,
            )
        except CaptureError as exc:
            print(f"swabd: calibrate reference: {exc}; nothing written", file=sys.stderr)
            return 1
    out = _out(config, args.out, config.calibration.grip_file, "[calibration] grip_file")
    return calibrate_grip(config, sim=args.sim, seed=args.seed, out=out, progress=progress)


# -- reference -----------------------------------------------------------------------------------
def calibrate_reference(
    config: Config,
    *,
    sim: bool,
    seed: int,
    devices_file: str | None,
    out: Path,
    progress: Callable[[str], None],
) -> int:
    """`swabd calibrate reference`: the bare film captured once settled, on the simulated
    sensor bench or the configured camera and pumps, written to ``out``."""
    camera: Camera
    pumps: Pumps
    clock: Clock
    if sim:
        bench = SensorBench(config.sim, np.random.default_rng(seed))
        camera, pumps, clock = bench.camera, bench.pumps, bench
        source = f"hal_sim sensor bench, seed {seed}"
    else:
        paths = read_devices_file(devices_file) if devices_file else {}
        driver = make_camera(config, paths)  # built as the daemon builds them
        camera, pumps, clock = driver, make_pumps(config, paths), WallClock()
        source = f"camera {driver.settings.source}"
    image, report, settings = _capture(config, camera, pumps, clock, progress)
    made = provenance(
        config,
        "swabd calibrate reference",
        source,
        settle={
            "vacuum_settled_s": report.vacuum_settled_s,
            "lights_settled_s": report.lights_settled_s,
            "finished_s": report.finished_s,
            "restarts": report.restarts,
            "spread_fraction": report.spread_fraction,
            "sensor_kpa": report.sensor_kpa,
        },
        settings={
            "sensor_vacuum_kpa": config.sequencer.sensor_vacuum_kpa,
            "reference_frames": config.tactile.reference_frames,
            "image_size_px": [config.tactile.image_width_px, config.tactile.image_height_px],
            "sensing_centre_px": list(config.tactile.sensing_centre_px),
            "sensing_radius_px": config.tactile.sensing_radius_px,
        },
    )
    reference = CalibratedReference(ReferenceFrame(image, dict(settings)), made)
    reference.save(out)
    print(
        f"bare-film reference written to {out} ({source}): vacuum settled after "
        f"{report.vacuum_settled_s:.2f} s, lights after {report.lights_settled_s:.2f} s, "
        f"{config.tactile.reference_frames} frames averaged by {report.finished_s:.2f} s "
        f"(spread {100 * report.spread_fraction:.2f} %, {report.restarts} restarts)"
    )
    return 0


def _capture(
    config: Config, camera: Camera, pumps: Pumps, clock: Clock, progress: Callable[[str], None]
) -> tuple[np.ndarray, CaptureReport, dict[str, float | str]]:
    """The devices' lifecycle around the capture: open, pumps ready, activate; at the end the
    film's vacuum is released (the firmware vents too) and both are closed."""
    try:
        camera.open()
        pumps.open()
        reason = pumps.wait_ready(config.daemon.startup_timeout_s)
        if reason:
            raise CaptureError(f"pumps: {reason}")
        camera.activate()
        pumps.activate()
        image, report = capture_reference(camera, pumps, clock, config, progress)
        return image, report, camera.negotiated()
    finally:
        if pumps.lifecycle is Lifecycle.ACTIVE:
            pumps.set_pressures(0.0, 0.0)
        pumps.close()
        camera.close()


# -- force ---------------------------------------------------------------------------------------
def rig_session(config: Config, seed: int, progress: Callable[[str], None]) -> RigSession:
    """The simulated gauge rig (``[sim]``) with its first swab gripped, the reference and that
    swab's zero blob taken. Its swabs are drawn from the rig's own stream (``hal_sim.rig``),
    never an episode's."""
    rng = np.random.default_rng(seed)
    rig = CalibrationRig(config.sim, rng)
    return RigSession(config.tactile, rig, rng, config.sim.rig.gripper_kpa, seed, progress)


def _rig_readings(config: Config, session: RigSession, jitter: bool) -> SampleSet:
    """``[sim.rig]``'s loads along each direction over its range, on its number of fresh
    swabs."""
    r = config.sim.rig
    return session.readings(r.loads_per_direction, r.load_range_n, jitter, r.swabs)


def simulated_force_calibration(
    config: Config, seed: int, progress: Callable[[str], None] | None = None
) -> CalibrationReport:
    """The one-shot simulated calibration (`swabd calibrate force --sim`): 160 evenly spaced
    rig readings on [sim.rig] swabs swabs to fit, 160 random ones on as many other swabs to
    judge it (the swab-to-swab error included)."""
    progress = progress or (lambda _: None)
    session = rig_session(config, seed, progress)
    data = _rig_readings(config, session, jitter=False)
    holdout = _rig_readings(config, session, jitter=True)
    return fit_and_validate(config, data, holdout, progress)


def calibrate_force(
    config: Config,
    *,
    samples: str | None,
    holdout: str | None,
    collect_sim: str | None,
    sim: bool,
    seed: int,
    out: str | None,
    progress: Callable[[str], None],
    collected: SampleSet | None = None,
) -> int:
    """`swabd calibrate force`: fit gauge readings (a CSV, the simulated rig's, or
    ``collected`` on the device), judge the fit, write it (to ``out`` or [force]
    calibration_file) unless refused."""
    if collect_sim:
        session = rig_session(config, seed, progress)
        data = _rig_readings(config, session, jitter=False)
        path = Path(collect_sim)
        write_samples(path, data, [f"swabd force calibration samples: {data.source}"])
        print(f"{len(data.samples)} samples written to {path} ({data.source})")
        return 0
    held: SampleSet | None  # the hold-out readings the fit is validated on (None: none)
    if collected is not None:  # judged leave-one-swab-out, as a CSV of several swabs is
        data, held = collected, None
        report = fit_and_validate(config, data, held, progress)
    elif sim:
        session = rig_session(config, seed, progress)
        data = _rig_readings(config, session, jitter=False)
        held = _rig_readings(config, session, jitter=True)
        report = fit_and_validate(config, data, held, progress)
    else:
        assert samples is not None
        spread_kpa = config.calibration.force.max_pressure_spread_kpa
        data = read_samples(samples, spread_kpa)
        held = read_samples(holdout, spread_kpa) if holdout else None
        report = fit_and_validate(config, data, held, progress)
    range_n = config.calibration.force.validation_range_n
    print_report(report, range_n)
    reason = refusal(config, report, data)
    if reason:
        print(f"swabd: force calibration refused: {reason}; nothing written", file=sys.stderr)
        return 2
    extra = {
        "samples": data.source,
        "samples_sha256": data.sha256,
        "holdout": held.source if held is not None else "",
        "validation": {
            "method": report.method,
            "range_n": list(range_n),
            "mean_error_n": report.validation_mae_n,
            "max_error_n": report.validation_max_error_n,
            "readings": report.validation_samples,
            "per_swab": {
                name: {"mean_error_n": mean, "max_error_n": worst, "readings": count}
                for name, (mean, worst, count) in report.per_swab.items()
            },
        },
        "settings": {
            "gripper_kpa": data.gripper_kpa,
            "image_size_px": [config.tactile.image_width_px, config.tactile.image_height_px],
            "sensing_centre_px": list(config.tactile.sensing_centre_px),
        },
    }
    cal = dataclasses.replace(
        report.calibration,
        provenance=provenance(config, "swabd calibrate force", data.source, **extra),
    )
    path = Path(out) if out else force_file(config)
    write_atomic(path, (cal.to_json() + "\n").encode())
    print(f"force calibration written to {path} ({cal.source})")
    return 0


class DeviceFrames:
    """``force_collect.Frames`` from a hal camera: the next frame after the call."""

    def __init__(self, camera: Camera, timeout_s: float) -> None:
        self.camera, self.timeout_s = camera, timeout_s

    def next_frame(self) -> TactileFrame:
        before = self.camera.latest()
        seen = -1 if before is None else before.sequence
        end = time.monotonic() + self.timeout_s
        while time.monotonic() < end:
            frame = self.camera.latest()
            if frame is not None and frame.sequence != seen:
                return frame
            time.sleep(0.005)
        raise DataError(
            f"camera: no new frame within {self.timeout_s:g} s ({self.camera.link_fault()})"
        )


class TerminalTechnician:
    """``force_collect.Technician`` at the terminal: each step printed, Enter when done."""

    def __init__(self, ask: Callable[[str], str] = input) -> None:
        self.ask = ask

    def do(self, step: Step) -> None:
        answer = self.ask(f"{step.text}; Enter when steady (q: stop) ")
        if answer.strip().lower() == "q":
            raise DataError("calibrate force --collect: stopped by the technician")


class TypedGauge:
    """``force_collect.Gauge``: the technician types the gauge's reading (no gauge port)."""

    name = "typed in"

    def __init__(self, ask: Callable[[str], str] = input) -> None:
        self.ask = ask

    def read_n(self) -> float:
        while True:
            text = self.ask("  the gauge's reading, N: ").strip()
            try:
                value = abs(float(text))
            except ValueError:
                value = math.nan
            if math.isfinite(value):
                return value
            print(f"  {text!r} is not a number of newtons; again", file=sys.stderr)


class SimRigStation:
    """The simulated gauge rig ([sim.rig]) as the technician, the camera and the gauge of
    ``force_collect``: a step is carried out exactly (the load pressed is the asked one), each
    frame is a new photograph of the film under it, and the gauge's reading is sent as a line
    in the configured format and parsed as the serial gauge parses it."""

    name = "hal_sim rig gauge"

    def __init__(self, config: Config, seed: int) -> None:
        self.rig = CalibrationRig(config.sim, np.random.default_rng(seed))
        s = config.calibration.force_collect
        self._pattern, self._unit_n = compile_pattern(s.gauge_line_pattern), s.gauge_unit_n
        self._bare = True
        self._axis, self._force_n = "x", 0.0
        self._gauge_n = math.nan
        self.seed = seed

    def do(self, step: Step) -> None:
        if step.kind == "bare":
            self._bare = True
            return
        if step.kind == "swab":
            if step.swab > self.rig.swabs:
                self.rig.new_swab()
            self._bare, self._axis, self._force_n = False, "x", 0.0
            return
        self._axis, self._force_n = AXES[step.axis], step.sign * step.load_n

    def next_frame(self) -> TactileFrame:
        if self._bare:
            return self.rig.bare_film()
        reading = self.rig.apply_force(self._axis, self._force_n)
        self._gauge_n = reading.gauge_force_n
        return reading.frame

    def read_n(self) -> float:
        line = f"{self._gauge_n / self._unit_n:+.4f} N\r\n"  # what a gauge prints
        value = parse_gauge_line(line, self._pattern, self._unit_n)
        assert value is not None, line  # the configured pattern must read the line
        return value


def collect_force(config: Config, args: argparse.Namespace, progress: Callable[[str], None]) -> int:
    """`swabd calibrate force --collect CSV`: the procedure of ``swabd.calibration.
    force_collect`` on the device (or ``--rig sim``), the readings written to CSV, then the
    fit as ``--samples CSV`` does it."""
    s = config.calibration.force_collect
    path = Path(args.collect)
    if args.rig == "sim":
        station = SimRigStation(config, args.seed)
        collection = Collection(
            config.tactile,
            s,
            station,
            station,
            station,
            lambda kpa: None,  # the rig's gripper holds [sim.rig] gripper_kpa
            config.sim.rig.gripper_kpa,
            progress,
        )
        data = collection.run(f"hal_sim rig, seed {args.seed}")
    else:
        data = _collect_on_device(config, args.devices, progress)
    write_samples(path, data, [f"swabd calibrate force --collect: {data.source}"])
    print(f"{len(data.samples)} readings written to {path} ({data.source})")
    reread = read_samples(path, config.calibration.force.max_pressure_spread_kpa)
    return calibrate_force(
        config,
        samples=None,
        holdout=None,
        collect_sim=None,
        sim=False,
        seed=args.seed,
        out=args.out,
        progress=progress,
        collected=reread,
    )


def _collect_on_device(
    config: Config, devices_file: str | None, progress: Callable[[str], None]
) -> SampleSet:
    s = config.calibration.force_collect
    paths = read_devices_file(devices_file) if devices_file else {}
    camera, pumps = make_camera(config, paths), make_pumps(config, paths)
    try:
        gauge: Gauge = (
            SerialGauge(
                s.gauge_port, s.gauge_baud, s.gauge_line_pattern, s.gauge_unit_n, s.gauge_timeout_s
            )
            if s.gauge_port
            else TypedGauge()
        )
    except (OSError, ValueError) as exc:
        raise DataError(f"calibration.force_collect.gauge_port = {s.gauge_port!r}: {exc}") from None
    vacuum_kpa = config.sequencer.sensor_vacuum_kpa
    tolerance = config.sequencer.pressure_tolerance_kpa
    timeout_s = config.daemon.startup_timeout_s

    def set_gripper(kpa: float) -> None:
        """Gripper to ``kpa`` with the film's vacuum held; back once both are within the
        sequencer's tolerance."""
        pumps.set_pressures(kpa, vacuum_kpa)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            state = pumps.state()
            if (
                state is not None
                and abs(state.gripper_kpa - kpa) <= tolerance
                and abs(state.sensor_kpa - vacuum_kpa) <= tolerance
            ):
                return
            time.sleep(0.02)
        raise DataError(
            f"pumps: gripper {kpa:g} kPa / film {vacuum_kpa:g} kPa not reached in {timeout_s:g} s"
        )

    try:
        camera.open()
        pumps.open()
        for name, device in (("pumps", pumps), ("camera", camera)):
            reason = device.wait_ready(timeout_s)
            if reason:
                raise DataError(f"{name}: {reason}")
        camera.activate()
        pumps.activate()
        collection = Collection(
            config.tactile,
            s,
            DeviceFrames(camera, s.frame_timeout_s),
            TerminalTechnician(),
            gauge,
            set_gripper,
            config.sequencer.gripper_kpa,
            progress,
        )
        return collection.run(f"device: camera {camera.settings.source}")
    except (OSError, ValueError) as exc:  # a serial link, a gauge line
        raise DataError(str(exc)) from None
    finally:
        if pumps.lifecycle is Lifecycle.ACTIVE:
            pumps.set_pressures(0.0, 0.0)
        pumps.close()
        camera.close()
        if isinstance(gauge, SerialGauge):
            gauge.close()


# -- grip ----------------------------------------------------------------------------------------
def calibrate_grip(
    config: Config,
    *,
    sim: bool,
    seed: int,
    out: Path,
    progress: Callable[[str], None],
) -> int:
    """`swabd calibrate grip --sim`: the swab centred on the simulated grip rig; the result
    written to ``out``."""
    if not sim:
        print(
            "swabd: calibrate grip: on the device the adjustment moves the arm with the gripper "
            "open; that runs in the daemon's GRIP phase, not in this tool (docs/calibration.md); "
            "use --sim",
            file=sys.stderr,
        )
        return 2
    force = load_force(config)  # the camera mounting (image -> tool), already calibrated
    rig = GripRig(config.sim, np.random.default_rng(seed))
    s = config.calibration.grip
    try:
        a, attempts = centre_swab(rig, config.tactile, s, force.image_to_tool, progress)
    except NotCentredError as exc:
        print(f"swabd: grip calibration failed: {exc}; nothing written", file=sys.stderr)
        return 2
    shifts = [x.shift_mm for x in attempts if x.shift_mm is not None]
    correction = (sum(x[0] for x in shifts), sum(x[1] for x in shifts))
    source = f"hal_sim grip rig, seed {seed}"
    calibration = GripCalibration(
        image_px_per_mm=a,
        correction_mm=correction,
        initial_offset_px=attempts[0].offset_px,
        residual_offset_px=attempts[-1].offset_px,
        tolerance_px=s.tolerance_px,
        attempts=len(attempts),
        centre_px=(
            float(config.tactile.sensing_centre_px[0]),
            float(config.tactile.sensing_centre_px[1]),
        ),
        provenance=provenance(
            config,
            "swabd calibrate grip",
            source,
            settings={
                "gripper_kpa": config.sim.rig.gripper_kpa,
                "tolerance_px": s.tolerance_px,
                "max_attempts": s.max_attempts,
                "nominal_px_per_mm": s.nominal_px_per_mm,
                "force_calibration": force.source,
            },
        ),
    )
    calibration.save(out)
    residual_mm = np.linalg.solve(a, np.array(calibration.residual_offset_px))
    print(
        f"grip calibration written to {out} ({source}): first grip "
        f"{math.hypot(*calibration.initial_offset_px):.2f} px off-centre, centred in "
        f"{calibration.attempts} grips; residual {calibration.residual_px:.2f} px "
        f"({float(np.linalg.norm(residual_mm)):.3f} mm; tolerance {s.tolerance_px} px); "
        f"correction ({correction[0]:+.3f}, {correction[1]:+.3f}) mm"
    )
    return 0
