"""`swabd calibrate force --collect`: the device procedure, run on the simulator's rig, its
serial gauge over a pseudo-terminal, and the terminal technician's prompts."""

from __future__ import annotations

import argparse
import json
import os
import pty
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from drivers.gauge import SerialGauge, compile_pattern, parse_gauge_line
from swabd.app.calibrate import (
    DeviceFrames,
    SimRigStation,
    TerminalTechnician,
    TypedGauge,
    collect_force,
)
from swabd.app.registry import Config, load
from swabd.calibration.common import Progress
from swabd.calibration.force_collect import Collection, Step, load_plan
from swabd.calibration.force_fit import read_samples
from swabd.core.errors import DataError
from swabd.core.hal import TactileFrame
from swabd.sensing.force import ForceCalibration

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def config() -> Config:
    return load(ROOT / "config.toml")


def test_the_plan_is_the_papers_160_readings_over_four_swabs(config: Config) -> None:
    s = config.calibration.force_collect
    plan = load_plan(s)
    assert [len(p) for p in plan] == [40, 40, 40, 40]
    loads = sorted(load for p in plan for axis, sign, load in p if (axis, sign) == (0, 1.0))
    np.testing.assert_allclose(loads, np.linspace(*s.load_range_n, s.loads_per_direction))
    for swab in plan:  # each swab spans the range in every direction
        for direction in {(a, g) for a, g, _ in swab}:
            got = [load for a, g, load in swab if (a, g) == direction]
            lo, hi = s.load_range_n
            assert max(got) - min(got) >= 0.85 * (hi - lo)


def test_collect_on_the_sim_rig_writes_the_csv_the_fit_reads_and_fits(
    config: Config, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv, out = tmp_path / "readings.csv", tmp_path / "force.json"
    args = argparse.Namespace(
        collect=str(csv), rig="sim", seed=7, out=str(out), devices=None, quiet=True
    )
    assert collect_force(config, args, Progress("t", True)) == 0
    data = read_samples(csv, config.calibration.force.max_pressure_spread_kpa)
    assert len(data.samples) == 160
    assert sorted({s.swab for s in data.samples}) == ["1", "2", "3", "4"]
    # the gauge's sign is the direction's: z is pushed back, x-/y- negative
    z = [s.force_n for s in data.samples if s.axis == 2]
    assert all(f < 0 for f in z)
    assert sum(s.force_n < 0 for s in data.samples if s.axis == 0) == 32
    text = capsys.readouterr().out
    assert "leave-one-swab-out cross-validation (4 swabs)" in text
    cal = ForceCalibration.loads(out.read_text(), out)
    provenance = json.loads(out.read_text())["provenance"]
    assert provenance["samples"] == str(csv)
    assert provenance["validation"]["mean_error_n"] <= config.calibration.force.max_mean_error_n
    # the collected readings reproduce the gauge: the fit's force at each reading's offset
    errors = [
        abs(cal.estimate(cal.tactile_from_offset(*s.offset_px), 1e9).force_n[s.axis] - s.force_n)
        for s in data.samples
        if 0.05 <= abs(s.force_n) <= 0.35
    ]
    assert float(np.mean(errors)) <= config.calibration.force.max_mean_error_n


class Pty:
    """A pseudo-terminal: the gauge's end (``write``) and the port's name."""

    def __init__(self) -> None:
        self.master, slave = pty.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        self._slave = slave

    def write(self, text: str) -> None:
        os.write(self.master, text.encode())

    def close(self) -> None:
        os.close(self.master)
        os.close(self._slave)


def _gauge(config: Config, port: str, timeout_s: float | None = None) -> SerialGauge:
    s = config.calibration.force_collect
    return SerialGauge(
        port, s.gauge_baud, s.gauge_line_pattern, s.gauge_unit_n, timeout_s or s.gauge_timeout_s
    )


def test_the_serial_gauge_reads_the_first_line_after_asking(config: Config) -> None:
    link = Pty()
    gauge = _gauge(config, link.port)
    try:
        link.write("0.3000 N\r\n")  # an older reading: dropped
        time.sleep(0.2)
        threading.Timer(0.2, lambda: link.write("PEAK\r\n-0.1234 N\r\n")).start()
        assert gauge.read_n() == pytest.approx(0.1234)
    finally:
        gauge.close()
        link.close()


def test_a_silent_or_garbled_gauge_is_one_line(config: Config) -> None:
    link = Pty()
    gauge = _gauge(config, link.port, timeout_s=0.5)
    try:
        threading.Timer(0.1, lambda: link.write("hello\r\n")).start()
        with pytest.raises(ValueError) as info:
            gauge.read_n()
        message = str(info.value)
        assert message == (
            f"gauge {link.port}: no reading line within 0.5 s (last line 'hello'; "
            "calibration.force_collect.gauge_line_pattern, gauge_baud?)"
        )
    finally:
        gauge.close()
        link.close()


def test_gauge_line_formats() -> None:
    newtons = compile_pattern(r"(?P<force>[-+]?[0-9]*\.?[0-9]+)\s*N\b")
    assert parse_gauge_line("  +0.250 N", newtons, 1.0) == pytest.approx(0.25)
    assert parse_gauge_line("ST,GS,  12.5 gf", newtons, 1.0) is None
    grams = compile_pattern(r"(?P<force>[-+]?[0-9.]+)\s*gf")
    assert parse_gauge_line("ST,GS,  12.5 gf", grams, 0.00980665) == pytest.approx(0.1225831)
    with pytest.raises(ValueError, match="needs a group"):
        compile_pattern(r"[0-9.]+ N")
    with pytest.raises(ValueError, match="is not a number"):
        parse_gauge_line("1.2.3 gf", grams, 1.0)


class FakeCamera:
    """A hal camera whose frames come from the sim rig station on demand."""

    def __init__(self, station: SimRigStation) -> None:
        self.station = station
        self.frame: TactileFrame | None = None

    def latest(self) -> TactileFrame | None:
        self.frame = self.station.next_frame()  # a new photograph each time it is looked at
        return self.frame

    def link_fault(self) -> str:
        return ""


def test_the_terminal_procedure_prompts_each_step_and_reads_typed_gauge_values(
    config: Config,
) -> None:
    """The device path (terminal technician, typed gauge, frames from a hal camera) on the
    simulated rig: the technician's hands are the station, their typing the prompts' answers."""
    s = config.calibration.force_collect
    small = type(s)(**{**s.__dict__, "loads_per_direction": 2, "swabs": 1})
    station = SimRigStation(config, 7)
    prompts: list[str] = []
    steps: list[Step] = []

    def answer(prompt: str) -> str:
        prompts.append(prompt)
        if prompt.strip().startswith("the gauge's reading"):
            first = sum("reading" in p for p in prompts) == 1
            return "oops" if first else repr(station.read_n())
        return ""

    class Hands(TerminalTechnician):
        def do(self, step: Step) -> None:
            steps.append(step)
            station.do(step)
            super().do(step)

    grips: list[float] = []
    collection = Collection(
        config.tactile,
        small,
        DeviceFrames(FakeCamera(station), 1.0),  # type: ignore[arg-type]
        Hands(answer),
        TypedGauge(answer),
        grips.append,
        19.0,
        lambda _: None,
    )
    data = collection.run("test rig")
    assert len(data.samples) == 10
    assert [st.kind for st in steps[:2]] == ["bare", "swab"]
    assert prompts[0] == (
        "take any swab out of the gripper: the film is bare; Enter when steady (q: stop) "
    )
    assert prompts[1].startswith("insert swab 1 of 1 into the open gripper")
    assert prompts[2].startswith("swab 1: press the gauge on the tip along x+ to about 0.01 N")
    assert grips == [0.0, 0.0, 19.0, 0.0]  # open for the bare film and the insertion, closed
    # the typo was asked again, not recorded
    assert sum("reading" in p for p in prompts) == 11


def test_the_technician_can_stop(config: Config) -> None:
    with pytest.raises(DataError, match="stopped by the technician"):
        TerminalTechnician(lambda _: "q").do(Step("bare", "film bare"))
