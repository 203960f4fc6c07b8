"""Config loading: types, ranges, unknown and missing keys, one-line errors naming the key."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

from swabd.core.config import ConfigError, load, param, parse_section

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Inner:
    gain_n: float = param("a gain", min=0.0, max=2.0)


@dataclass(frozen=True)
class Example:
    count: int = param("a count", min=1, max=10)
    mode: str = param("a mode", choices=("a", "b"))
    limits_kpa: tuple[float, ...] = param("two limits", length=2)
    enabled: bool = param("a flag")
    inner: Inner = param("a table")  # noqa: RUF009 - a field(), not a shared default


GOOD = {"count": 3, "mode": "a", "limits_kpa": [1, 2.5], "enabled": True, "inner": {"gain_n": 1}}


def test_parses_and_converts_types() -> None:
    value = parse_section(Example, GOOD, "ex")
    assert value.count == 3
    assert value.limits_kpa == (1.0, 2.5)
    assert isinstance(value.inner.gain_n, float)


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
