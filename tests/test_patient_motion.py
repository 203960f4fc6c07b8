"""The patient's head moving (hal_sim/patient_motion.py): seeded, bounded by its amplitudes,
events at their rate and speed, and the simulated throat following it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hal_sim.patient import random_patient
from hal_sim.patient_motion import PatientMotion
from hal_sim.settings import PatientMotionSettings, load_sim
from hal_sim.swab import random_swab
from hal_sim.world import SimWorld
from swabd.core.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
AXIS = np.array([1.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def sim():
    return load_sim(ROOT / "config.toml").sim


def moving(settings: PatientMotionSettings, **change: object) -> PatientMotionSettings:
    base = dict(sway_amplitude_mm=2.0, breathing_amplitude_mm=0.5)
    return dataclasses.replace(settings, **{**base, **change})


def test_the_motion_is_seeded_and_bounded_by_its_amplitudes(sim) -> None:
    s = moving(sim.patient_motion)
    a = PatientMotion(s, AXIS, np.random.default_rng(1))
    b = PatientMotion(s, AXIS, np.random.default_rng(1))
    times = np.arange(0.0, 60.0, 0.01)
    path = np.array([a.offset_world_m(t) for t in times])
    assert np.array_equal(path, np.array([b.offset_world_m(t) for t in times]))
    # three components of 2 mm / sqrt(3) each: at most 2 sqrt(3) mm per axis, plus breathing
    bound_m = (2.0 * np.sqrt(3.0) + 0.5) * 1e-3
    assert np.abs(path).max() <= bound_m
    assert np.abs(path).max(axis=0).min() > 0.5e-3  # every axis moves
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / 0.01
    assert speed.max() < 0.03  # slow: sway and breathing, no event


def test_head_events_come_at_their_rate_with_their_speed_and_travel(sim) -> None:
    s = moving(sim.patient_motion, sway_amplitude_mm=0.0, breathing_amplitude_mm=0.0)
    s = dataclasses.replace(s, head_events_per_min=2.0)
    counts = []
    for seed in range(40):
        m = PatientMotion(s, AXIS, np.random.default_rng(seed))
        counts.append(len(m.head_events))
        for e in m.head_events:
            assert 0.03 <= abs(e.velocity_mps) <= 0.1
            assert 3.0 <= abs(e.velocity_mps) * e.duration_s * 1e3 <= 10.0 + 1e-9
        # the head ends where its events took it (overlapping events add up)
        total_m = sum(e.velocity_mps * e.duration_s for e in m.head_events)
        assert m.offset_world_m(200.0)[0] == pytest.approx(total_m, abs=1e-12)
    # a Poisson process at 2/min over the 180 s horizon: 6 events on average
    assert 4.5 < np.mean(counts) < 7.5
    none = dataclasses.replace(s, head_events_per_min=0.0)
    assert PatientMotion(none, AXIS, np.random.default_rng(0)).head_events == []


def test_a_swallow_brings_the_wall_forward_and_back(sim) -> None:
    s = moving(sim.patient_motion, sway_amplitude_mm=0.0, breathing_amplitude_mm=0.0)
    s = dataclasses.replace(s, swallows_per_min=3.0)
    m = PatientMotion(s, AXIS, np.random.default_rng(3))
    along = np.array([m.offset_world_m(t)[0] for t in np.arange(0.0, 180.0, 0.01)])
    assert along.min() == pytest.approx(-3e-3, abs=1e-5)  # towards the swab, 3 mm
    assert along.max() == 0.0 and along[-1] == 0.0  # and back


def test_the_simulated_throat_follows_the_head_only_when_the_motion_is_on(sim) -> None:
    def mouth_path(settings) -> np.ndarray:
        rng = np.random.default_rng([7, 0])
        patient, swab = random_patient(settings, rng), random_swab(settings, rng)
        world = SimWorld(settings, patient, rng, swab)
        path = []
        for k in range(1, 200):
            world.advance(k * 0.01)
            path.append(world.mouth_pose_world().position_m)
        return np.array(path)

    still = mouth_path(sim)
    assert np.ptp(still, axis=0).max() == 0.0  # the default: the head holds still
    on = dataclasses.replace(sim, patient_motion=moving(sim.patient_motion))
    moved = mouth_path(on)
    assert 1e-4 < np.abs(moved - still[0]).max() <= 4e-3


def test_bad_motion_ranges_are_one_line_errors(sim) -> None:
    with pytest.raises(ConfigError, match="sway_frequency_hz"):
        dataclasses.replace(sim.patient_motion, sway_frequency_hz=(0.5, 0.05)).validate()
    with pytest.raises(ConfigError, match="head_event_travel_mm"):
        dataclasses.replace(sim.patient_motion, head_event_travel_mm=(5.0, 1.0)).validate()
