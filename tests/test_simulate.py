"""End to end: seeded samplings in stepped time through the real perception and control code."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.core.config import ConfigError
from swabd.evaluation.simulate import Episode, check_sim_matches_device, summarise

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def config():
    return load(ROOT / "config.toml")


@pytest.fixture(scope="module")
def episode_result(config):
    return Episode(config, load_force(config), seed=1, index=0).run()


def test_a_full_sampling_succeeds(config, episode_result) -> None:
    r = episode_result
    assert r.success, r.fault
    assert r.phase == "done" and r.fault == ""
    lo, hi = config.sequencer.force_band_n
    for area in config.sequencer.areas:
        assert r.area_strokes[area] == config.sequencer.strokes_per_area
        assert lo <= r.area_forces_n[area] <= hi
    assert r.peak_force_n <= config.safety.soft_force_limit_n


def test_perception_tracks_the_simulator_truth(episode_result) -> None:
    summary = summarise([episode_result])
    assert summary["force_estimate_mae_n"] < 0.02
    assert summary["blob_centre_error_px"] < 0.5


def test_episodes_are_deterministic(config, episode_result) -> None:
    again = Episode(config, load_force(config), seed=1, index=0).run()
    assert again.duration_s == episode_result.duration_s
    assert again.peak_force_n == episode_result.peak_force_n
    assert again.force_errors_n == episode_result.force_errors_n


def test_cli_json_summary_is_the_last_line() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "sim", "--episodes", "1", "--seed", "3", "--json"],
        capture_output=True,
        text=True,
        check=False,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    for key in (
        "episodes",
        "successes",
        "success_rate",
        "peak_force_n",
        "mean_sampling_force_n",
        "duration_s",
        "force_estimate_mae_n",
        "blob_centre_error_px",
        "realtime_factor",
        "faults",
    ):
        assert key in summary
    assert set(summary["duration_s"]) == {"median", "max"}
    assert summary["episodes"] == 1


def test_simulator_must_render_the_configured_sensor(config) -> None:
    renderer = dataclasses.replace(config.sim.renderer, sensing_radius_px=150.0)
    broken = config.replace("sim", renderer=renderer)
    with pytest.raises(ConfigError, match=r"sim\.renderer\.sensing_radius_px"):
        check_sim_matches_device(broken)


def test_a_second_sampling_captures_its_own_zero_blob(config) -> None:
    """A daemon runs sampling after sampling: each new swab gets a new zero-force blob."""
    episode = Episode(config, load_force(config), seed=2, index=0)
    result = episode.run()
    assert result.success
    cycle, world = episode.cycle, episode.world
    first_zero = cycle.perception.zero
    assert first_zero is not None and cycle.reset()
    t = result.sim_time_s + 0.5
    world.advance(t)
    assert cycle.start(t) == ""
    assert cycle.perception.zero is None  # captured again in this task's GRIP
    for _ in range(int(4.0 / config.cycle.period_s)):
        t += config.cycle.period_s
        world.advance(t)
        record = cycle.step(t)
        if cycle.perception.zero is not None:
            break
    assert cycle.perception.zero is not None, record.fault
    assert record.fault == ""


class _InForcePumps:
    """The episode's pumps, reporting an in-force setpoint the test chooses (as the serial
    driver reports the MCU's) and recording what the cycle sends."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.sent: list[tuple[float, float]] = []
        self.in_force: tuple[float, float] | None = None

    def state(self):
        state = self.inner.state()
        return None if state is None else dataclasses.replace(state, setpoint_kpa=self.in_force)

    def set_pressures(self, gripper_kpa: float, sensor_kpa: float) -> None:
        self.sent.append((gripper_kpa, sensor_kpa))
        self.inner.set_pressures(gripper_kpa, sensor_kpa)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


def test_the_cycle_resends_its_setpoint_after_a_reset_and_when_it_is_not_in_force(config):
    """Issue 12 item 14: the act stage re-sends the wanted setpoint when the telemetry's
    in-force setpoint differs from it, and after a reset, not only when it changes."""
    episode = Episode(config, load_force(config), seed=1, index=0)
    cycle, world = episode.cycle, episode.world
    pumps = _InForcePumps(cycle.pumps)
    cycle.pumps = pumps
    t = 0.0

    def step() -> tuple[float, float]:
        nonlocal t
        t += config.cycle.period_s
        world.advance(t)
        record = cycle.step(t)
        return (record.decision.gripper_kpa, record.decision.sensor_kpa)

    cycle.abort("test")  # IDLE -> HOLD: nothing moves, the setpoint stays as in IDLE
    wanted = step()
    assert pumps.sent == [wanted]  # the first cycle sends
    step()
    assert pumps.sent == [wanted]  # unchanged, not reported: not again
    pumps.in_force = wanted
    step()
    assert pumps.sent == [wanted]  # in force: not again
    pumps.in_force = (wanted[0] + 5.0, wanted[1])  # e.g. vented by a reset of the MCU
    step()
    assert pumps.sent == [wanted, wanted]
    pumps.in_force = wanted
    step()
    assert pumps.sent == [wanted, wanted]
    assert cycle.reset()  # the daemon's reset: IDLE, standing by with the sensor vacuum held
    cycle.standby()
    assert step() == wanted  # the same setpoint, reported in force
    assert pumps.sent == [wanted] * 3  # after a reset it goes out again all the same
    step()
    assert pumps.sent == [wanted] * 3
