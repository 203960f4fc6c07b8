"""Config loading: types, ranges, unknown and missing keys, one-line errors naming the key."""

from __future__ import annotations

import pickle
import subprocess
import sys
import tomllib
from dataclasses import FrozenInstanceError, dataclass, fields
from pathlib import Path

import pytest

from hal_sim.settings import SimSections, load_sim
from swabd.app.ctl import ControlSettings
from swabd.app.registry import (
    SECTION_NAMES,
    Config,
    load,
    load_section,
    load_sections,
    loads_sections,
)
from swabd.control.safety import SafetySettings
from swabd.core import config as loader
from swabd.core.config import ConfigError, Sections, param, parse_section, settings_class
from swabd.log.writer import LogSettings

ROOT = Path(__file__).resolve().parents[1]


@settings_class
class Inner:
    gain_n: float = param("a gain", min=0.0, max=2.0)


@settings_class
class Example:
    count: int = param("a count", min=1, max=10)
    mode: str = param("a mode", choices=("a", "b"))
    limits_kpa: tuple[float, float] = param("two limits")
    enabled: bool = param("a flag")
    inner: Inner = param("a table")


@settings_class(slots=True)
class Slotted:
    rate_hz: float = param("a rate", min=0.0)


@settings_class
class Tuples:
    sizes: tuple[int, ...] = param("any number of sizes")
    band_n: tuple[float, ...] = param("a band, sized by length=", length=2)
    pair: tuple[int, str] = param("an int, then a string")


@settings_class
class FixedWithLength:
    band_n: tuple[float, float] = param("a band", length=2)


GOOD = {"count": 3, "mode": "a", "limits_kpa": [1, 2.5], "enabled": True, "inner": {"gain_n": 1}}


def test_parses_and_converts_types() -> None:
    value = parse_section(Example, GOOD, "ex")
    assert value.count == 3
    assert value.limits_kpa == (1.0, 2.5)
    assert isinstance(value.inner.gain_n, float)


def test_tuple_length_is_the_types_or_length_or_free() -> None:
    good = {"sizes": [], "band_n": [1, 2], "pair": [1, "a"]}
    assert parse_section(Tuples, good, "t") == Tuples(sizes=(), band_n=(1.0, 2.0), pair=(1, "a"))
    assert parse_section(Tuples, {**good, "sizes": [1, 2, 3]}, "t").sizes == (1, 2, 3)
    for change, message in [
        ({"band_n": [1.0]}, "t.band_n = [1.0]: must have exactly 2 elements"),
        ({"pair": [1, "a", 2]}, "t.pair = [1, 'a', 2]: must have exactly 2 elements"),
        ({"pair": ["a", 1]}, "t.pair[0] = 'a': must be a int"),
        ({"pair": [1, 2]}, "t.pair[1] = 2: must be a string"),
    ]:
        with pytest.raises(ConfigError) as info:
            parse_section(Tuples, {**good, **change}, "t")
        assert str(info.value) == message
    with pytest.raises(TypeError, match="fixed-size tuple takes no length="):
        parse_section(FixedWithLength, {"band_n": [1, 2]}, "f")


def test_settings_class_is_a_frozen_dataclass_with_the_param_bounds() -> None:
    value = parse_section(Example, GOOD, "ex")
    with pytest.raises(FrozenInstanceError):
        value.count = 4  # type: ignore[misc]  # the assignment under test
    assert fields(Example)[0].metadata["min"] == 1 and hasattr(value, "__dict__")
    slotted = parse_section(Slotted, {"rate_hz": 2}, "s")
    assert Slotted.__slots__ == ("rate_hz",) and not hasattr(slotted, "__dict__")
    with pytest.raises(FrozenInstanceError):
        slotted.rate_hz = 1.0  # type: ignore[misc]  # the assignment under test


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"count": 0}, "ex.count = 0: must be >= 1"),
        ({"count": 2.5}, "ex.count = 2.5: must be an integer"),
        ({"count": True}, "ex.count = True: must be a int"),
        ({"mode": "c"}, "ex.mode = 'c': must be one of a, b"),
        ({"limits_kpa": [1]}, "ex.limits_kpa = [1]: must have exactly 2 elements"),
        ({"enabled": 1}, "ex.enabled = 1: must be true or false"),
        ({"inner": {"gain_n": 3}}, "ex.inner.gain_n = 3: must be <= 2.0"),
        ({"inner": {"gain_n": "x"}}, "ex.inner.gain_n = 'x': must be a float"),
        ({"inner": {"gian_n": 1}}, "ex.inner.gian_n: unknown key (allowed: gain_n)"),
        ({"extra": 1}, "ex.extra: unknown key"),
    ],
)
def test_errors_name_key_value_and_rule(change: dict, message: str) -> None:
    raw = {**GOOD, **change}
    with pytest.raises(ConfigError) as info:
        parse_section(Example, raw, "ex")
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_key_is_an_error() -> None:
    raw = dict(GOOD)
    del raw["mode"]
    with pytest.raises(ConfigError, match=r"ex\.mode: missing"):
        parse_section(Example, raw, "ex")


def test_shipped_config_loads_completely() -> None:
    config = load(ROOT / "config.toml")
    assert config.cycle.period_s == pytest.approx(0.008)
    assert config.sequencer.target_force_n < config.safety.soft_force_limit_n


def test_unknown_section_and_bad_toml(tmp_path: Path) -> None:
    text = (ROOT / "config.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "\n[bogus]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"\[bogus\]: unknown section"):
        load(bad)
    bad.write_text("this is = = not toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "absent.toml")


@dataclass(frozen=True, eq=False)
class Part(Sections):
    """A schema of two of the registry's sections."""

    safety: SafetySettings
    control: ControlSettings


@dataclass(frozen=True, eq=False)
class Mislabelled(Sections):
    control: LogSettings  # [control] is not a LogSettings table


def test_config_is_typed_and_pickles() -> None:
    config = load(ROOT / "config.toml")
    assert isinstance(config.safety, SafetySettings)
    assert isinstance(config.safety.soft_force_limit_n, float)
    assert config.path == ROOT / "config.toml" and set(config.raw) == set(SECTION_NAMES)
    copy = pickle.loads(pickle.dumps(config))  # the episodes of ``swabd sim --jobs``
    assert type(copy) is Config and copy.safety == config.safety
    with pytest.raises(FrozenInstanceError):
        config.safety = config.safety  # type: ignore[misc]  # the assignment under test
    changed = config.replace("daemon", log_dir="elsewhere")
    assert changed.daemon.log_dir == "elsewhere" and config.daemon.log_dir != "elsewhere"
    assert changed.safety is config.safety and type(changed) is Config


def test_registry_names_every_section_of_the_shipped_file() -> None:
    raw = tomllib.loads((ROOT / "config.toml").read_text())
    assert sorted(raw) == sorted(SECTION_NAMES)


def test_part_of_the_sections_still_rejects_unknown_ones(tmp_path: Path) -> None:
    text = (ROOT / "config.toml").read_text()
    part = loads_sections(text, "part.toml", Part)
    assert part.safety == load(ROOT / "config.toml").safety
    assert not hasattr(part, "avf")
    with pytest.raises(ConfigError) as info:
        loads_sections(text + "\n[bogus]\nx = 1\n", "part.toml", Part)
    assert (
        str(info.value)
        == f"part.toml: [bogus]: unknown section (allowed: {', '.join(SECTION_NAMES)})"
    )
    with pytest.raises(ConfigError, match=r"^part\.toml: \[safety\]: missing section$"):
        loads_sections("", "part.toml", Part)  # the schema's sections, in its order
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert load_section(path, ControlSettings) == load_sections(path, Part).control
    with pytest.raises(TypeError, match=r"Mislabelled\.control"):
        load_sections(path, Mislabelled)


def test_the_loader_checks_the_names_its_caller_knows() -> None:
    text = "[zone]\nx = 1\n"
    with pytest.raises(
        ConfigError, match=r"^t\.toml: \[zone\]: unknown section \(allowed: a, b\)$"
    ):
        loader.loads(text, "t.toml", Sections, known=("a", "b"))
    with pytest.raises(
        ConfigError, match=r"^t\.toml: y: unknown top-level key \(keys belong in a section: a, b\)$"
    ):
        loader.loads("y = 1\n" + text, "t.toml", Sections, known=("a", "b"))
    assert loader.loads(text, "t.toml", Sections, known=None).raw == {"zone": {"x": 1}}


def test_hal_sim_reads_its_section_alone(tmp_path: Path) -> None:
    """hal_sim cannot name the app's sections: the others of the file are not its to check."""
    path = tmp_path / "c.toml"
    path.write_text((ROOT / "config.toml").read_text() + "\n[daemon_extra]\nx = 1\n")
    sim = load_sim(path)
    assert isinstance(sim, SimSections) and sim.sim == load(ROOT / "config.toml").sim
    with pytest.raises(ConfigError, match=r"daemon_extra\]: unknown section"):
        load(path)


def test_every_key_is_documented() -> None:
    """Each key of config.toml has a comment at its end or in the block of lines above it."""
    lines = (ROOT / "config.toml").read_text().splitlines()
    for i, line in enumerate(lines):
        stripped = line.strip()
        if not stripped or stripped.startswith(("#", "[", "]", '"')) or "=" not in stripped:
            continue
        documented = "#" in line
        j = i - 1
        while not documented and j >= 0 and lines[j].strip() and not lines[j].startswith("["):
            documented = lines[j].strip().startswith("#")
            j -= 1
        assert documented, f"config.toml line {i + 1} has no comment: {line}"


def test_cli_reports_bad_config_in_one_line(tmp_path: Path) -> None:
    raw = tomllib.loads((ROOT / "config.toml").read_text())
    assert "avf" in raw
    text = (ROOT / "config.toml").read_text().replace("[safety]", "[safety]\nsoft_typo_n = 1", 1)
    bad = tmp_path / "typo.toml"
    bad.write_text(text)
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "check-config", "--config", str(bad)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert "safety.soft_typo_n: unknown key" in result.stderr
    assert "Traceback" not in result.stderr
