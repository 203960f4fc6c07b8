"""Property-based tests over mutated copies of config.toml (issue 5, "Bad input: config").

Every mutation must either load or raise ConfigError whose message is one line naming the
offending key (or, for a file that is not TOML / not UTF-8, the line and column); no other
exception may escape ``swabd.core.config.loads`` / ``load``. Examples are derandomised so CI
sees the
same cases on every run.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swabd.app.registry import SECTION_NAMES, load, loads
from swabd.core.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
BASE_BYTES = (ROOT / "config.toml").read_bytes()
BASE_TEXT = BASE_BYTES.decode("utf-8")
BASE_RAW = tomllib.loads(BASE_TEXT)
LINES = BASE_TEXT.splitlines(keepends=True)
NAME = "fuzz.toml"

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

_HEADER = re.compile(r"^\[([A-Za-z0-9_.]+)\]")
_KEY_LINE = re.compile(r"^([A-Za-z0-9_]+)\s*=")
_BARE = re.compile(r"[A-Za-z0-9_-]+")
#: A TOML / UTF-8 error points at the place in the file.
_LOCATED = re.compile(
    r"^not valid (TOML|UTF-8): .*\(at (end of document, )?line \d+, column \d+\)$"
)
#: Otherwise the message starts with the key path (or [section]) it is about.
_NAMES_KEY = re.compile(r"^\[?(" + "|".join(SECTION_NAMES) + r")(\]|\.|:| =)")
#: ... or it is a key or table that is not a section (bare or quoted, as TOML writes it).
_UNKNOWN_TOP = re.compile(
    r'^(\[?([A-Za-z0-9_-]+|"([^"\\]|\\.)*")\]?): unknown (section|top-level key) \('
)


@dataclass(frozen=True)
class Entry:
    """One ``key = value`` line of config.toml."""

    line: int  # index into LINES
    section: str  # dotted table name, e.g. "sim.swab"
    key: str

    @property
    def path(self) -> str:
        return f"{self.section}.{self.key}"

    @property
    def value(self) -> Any:
        table: Any = BASE_RAW
        for part in self.section.split("."):
            table = table[part]
        return table[self.key]


def _entries() -> tuple[list[Entry], list[int]]:
    entries: list[Entry] = []
    headers: list[int] = []
    section = ""
    for i, line in enumerate(LINES):
        if header := _HEADER.match(line):
            section = header.group(1)
            headers.append(i)
        elif (key := _KEY_LINE.match(line)) and section:
            entries.append(Entry(i, section, key.group(1)))
    return entries, headers


ENTRIES, HEADERS = _entries()
LIST_ENTRIES = [e for e in ENTRIES if isinstance(e.value, list)]


def _table(section: str) -> dict[str, Any]:
    table: Any = BASE_RAW
    for part in section.split("."):
        table = table[part]
    return table


def _section_of_line(index: int) -> str:
    section = ""
    for i in HEADERS:
        if i > index:
            break
        section = _HEADER.match(LINES[i]).group(1)  # type: ignore[union-attr]  # a header line
    return section


def _in_table(index: int, section: str) -> bool:
    """Line ``index`` belongs to table ``section`` or one of its sub-tables."""
    owner = _section_of_line(index)
    return owner == section or owner.startswith(f"{section}.")


def _toml_string(text: str) -> str:
    """A TOML basic string; non-printable characters escaped (TOML forbids raw controls)."""
    out = []
    for c in text:
        if c in '"\\':
            out.append("\\" + c)
        elif c.isprintable():
            out.append(c)
        else:
            out.append(f"\\u{ord(c):04X}" if ord(c) <= 0xFFFF else f"\\U{ord(c):08X}")
    return '"' + "".join(out) + '"'


def _toml_key(name: str) -> str:
    return name if _BARE.fullmatch(name) else _toml_string(name)


def toml_literal(value: Any) -> str:
    """A TOML literal for ``value`` (tomllib has no writer)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{" + ", ".join(f"{_toml_key(k)} = {toml_literal(v)}" for k, v in value.items()) + "}"
        )
    raise TypeError(value)


def _replace_line(index: int, new: str) -> str:
    return "".join(LINES[:index]) + new + "".join(LINES[index + 1 :])


def _insert_line(index: int, new: str) -> str:
    return "".join(LINES[:index]) + new + "".join(LINES[index:])


def _outcome(load_it: Any) -> str | None:
    """None if it loaded, else the ConfigError message checked to be one line."""
    try:
        load_it()
    except ConfigError as exc:
        message = str(exc)
        assert len(message.splitlines()) == 1, repr(message)
        assert message.startswith(f"{NAME}: "), message
        return message[len(NAME) + 2 :]
    return None


def _assert_located_or_names_a_key(message: str | None) -> None:
    if message is not None:
        assert (
            _LOCATED.match(message) or _NAMES_KEY.match(message) or _UNKNOWN_TOP.match(message)
        ), message


def _names(message: str, entry: Entry) -> bool:
    """The message names ``entry``: its full path, or its section and its name (a check
    across fields, e.g. 'safety: hard_force_limit_n must be above soft_force_limit_n')."""
    return entry.path in message or (
        message.startswith(f"{entry.section}:") and entry.key in message
    )


# Cross-field checks in hal_sim/renderer.py word the image size as 'the WxH image' without
# the key name; the section and the offending value are still named.
_UNNAMED_CROSS_CHECKS = {
    "sim.renderer.image_width_px": "sensing_centre_px",
    "sim.renderer.image_height_px": "sensing_centre_px",
}

# ---- value strategies ----------------------------------------------------------------------

bare_keys = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_0123456789-", min_size=1, max_size=12)
scalars = st.one_of(
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([0, -1, 10**30, -(10**30), 2**64]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, -1.0, 1e308, -1e308, 5e-324, float("nan"), float("inf")]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=20),
)
toml_values = st.recursive(
    scalars,
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(bare_keys, children, max_size=3)
    ),
    max_leaves=8,
)
entries = st.sampled_from(ENTRIES)


def _typo(name: str, data: st.DataObject) -> str:
    """One keyboard slip: drop, double, swap or replace a character, or change case."""
    i = data.draw(st.integers(0, len(name) - 1))
    kind = data.draw(st.sampled_from(["drop", "double", "swap", "replace", "upper", "suffix"]))
    if kind == "drop" and len(name) > 1:
        return name[:i] + name[i + 1 :]
    if kind == "double":
        return name[:i] + name[i] + name[i:]
    if kind == "swap" and i + 1 < len(name) and name[i] != name[i + 1]:
        return name[:i] + name[i + 1] + name[i] + name[i + 2 :]
    if kind == "upper" and name[i].isalpha():
        return name[:i] + name[i].upper() + name[i + 1 :]
    if kind == "replace":
        c = data.draw(st.sampled_from("abcdefghijklmnopqrstuvwxyz_0123456789"))
        if c != name[i]:
            return name[:i] + c + name[i + 1 :]
    return name + "s"


# ---- structural mutations through loads() --------------------------------------------------


def test_shipped_config_loads() -> None:
    assert _outcome(lambda: loads(BASE_TEXT, NAME)) is None
    assert len(ENTRIES) > 200 and len(LIST_ENTRIES) > 30


@FUZZ
@given(entry=entries)
def test_deleted_key_is_named_as_missing(entry: Entry) -> None:
    message = _outcome(lambda: loads(_replace_line(entry.line, ""), NAME))
    assert message is not None and message.startswith(f"{entry.path}: missing"), message


@FUZZ
@given(entry=entries, data=st.data())
def test_renamed_key_is_named_as_unknown(entry: Entry, data: st.DataObject) -> None:
    new = _typo(entry.key, data)
    line = LINES[entry.line].replace(entry.key, new, 1)
    message = _outcome(lambda: loads(_replace_line(entry.line, line), NAME))
    assert message is not None
    if new in _table(entry.section):  # collides with a sibling: TOML itself refuses
        assert _LOCATED.match(message), message
    else:
        assert message.startswith(f"{entry.section}.{new}: unknown key"), message


@FUZZ
@given(
    index=st.sampled_from(HEADERS),
    name=st.one_of(bare_keys, st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)),
    value=toml_values,
)
def test_unknown_key_is_named(index: int, name: str, value: Any) -> None:
    section = _HEADER.match(LINES[index]).group(1)  # type: ignore[union-attr]  # a header
    new = f"{_toml_key(name)} = {toml_literal(value)}\n"
    message = _outcome(lambda: loads(_insert_line(index + 1, new), NAME))
    assert message is not None
    if name in _table(section):
        assert _LOCATED.match(message), message
    else:
        assert message.startswith(f"{section}.{_toml_key(name)}: unknown key"), message


def _assert_loads_or_names(entry: Entry, value: Any) -> None:
    """The config with ``entry`` set to ``value`` loads, or its one-line error names the key
    (or is the section's known cross-field check)."""
    text = _replace_line(entry.line, f"{entry.key} = {toml_literal(value)}\n")
    message = _outcome(lambda: loads(text, NAME))
    if message is not None:
        other = _UNNAMED_CROSS_CHECKS.get(entry.path)
        assert _names(message, entry) or (
            other is not None and message.startswith(f"{entry.section}: {other}")
        ), message


@FUZZ
@given(entry=entries, value=toml_values)
def test_changed_value_loads_or_names_the_key(entry: Entry, value: Any) -> None:
    _assert_loads_or_names(entry, value)


NUMERIC_ENTRIES = [
    e for e in ENTRIES if isinstance(e.value, (int, float)) and not isinstance(e.value, bool)
]


@FUZZ
@given(
    entry=st.sampled_from(NUMERIC_ENTRIES),
    factor=st.sampled_from([-1.0, 0.0, 0.01, 0.1, 0.5, 0.9, 1.1, 2.0, 10.0, 100.0]),
    as_int=st.booleans(),
)
def test_scaled_number_loads_or_names_the_key(entry: Entry, factor: float, as_int: bool) -> None:
    """Plausible wrong numbers (the original scaled) reach range and cross-field checks,
    which random numbers almost never do."""
    value = entry.value * factor
    value = round(value) if as_int else float(value)
    _assert_loads_or_names(entry, value)


@FUZZ
@given(entry=st.sampled_from(LIST_ENTRIES), data=st.data())
def test_changed_list_length_loads_or_names_the_key(entry: Entry, data: st.DataObject) -> None:
    items = list(entry.value)
    if data.draw(st.booleans()) and items:
        del items[data.draw(st.integers(0, len(items) - 1)) :]
    else:
        items += data.draw(st.lists(st.sampled_from(items or [1.0]), min_size=1, max_size=4))
    text = _replace_line(entry.line, f"{entry.key} = {toml_literal(items)}\n")
    message = _outcome(lambda: loads(text, NAME))
    if message is not None:
        assert _names(message, entry), message


@FUZZ
@given(index=st.sampled_from(HEADERS), data=st.data())
def test_duplicated_table_or_key_is_a_located_toml_error(index: int, data: st.DataObject) -> None:
    end = next((h for h in HEADERS if h > index), len(LINES))
    if data.draw(st.booleans()):
        copy = "".join(LINES[index:end])  # the whole table again, at the end of the file
        text = BASE_TEXT + "\n" + copy
    else:
        keys = [e for e in ENTRIES if index < e.line < end]
        if not keys:
            return
        entry = data.draw(st.sampled_from(keys))
        text = _insert_line(entry.line + 1, LINES[entry.line])  # the same key twice
    message = _outcome(lambda: loads(text, NAME))
    assert message is not None and _LOCATED.match(message), message


@FUZZ
@given(index=st.integers(0, len(LINES) - 1))
def test_deleted_line_loads_or_names_a_key(index: int) -> None:
    """Deleting a header merges its keys into the table above (unknown keys there)."""
    message = _outcome(lambda: loads(_replace_line(index, ""), NAME))
    if message is None:
        assert not _KEY_LINE.match(LINES[index]) and not _HEADER.match(LINES[index])
    _assert_located_or_names_a_key(message)
    header = _HEADER.match(LINES[index])
    if header and message is not None:  # names the table above or the one that went missing
        names = (_section_of_line(index - 1).split(".")[0], header.group(1))
        assert any(name in message for name in names), message


@FUZZ
@given(
    section=st.sampled_from([*SECTION_NAMES, "sim.renderer"]),
    value=toml_values.filter(lambda v: not isinstance(v, dict)),
)
def test_section_replaced_by_a_value_names_the_section(section: str, value: Any) -> None:
    kept = "".join(line for i, line in enumerate(LINES) if not _in_table(i, section))
    parent, _, leaf = section.rpartition(".")
    line = f"{leaf} = {toml_literal(value)}\n"
    # a key of the parent table instead of the sub-table, or a key above the first header
    text = kept.replace(f"[{parent}]\n", f"[{parent}]\n{line}", 1) if parent else line + kept
    message = _outcome(lambda: loads(text, NAME))
    assert message is not None and message.startswith(f"{section} = "), message
    assert "must be a table" in message


# ---- byte-level mutations through load() (a file on disk) ----------------------------------


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("config_fuzz") / NAME


def _outcome_file(scratch: Path, data: bytes) -> str | None:
    # load() names the file by its full path; reduce it to NAME for the shared checks
    scratch.write_bytes(data)
    try:
        load(scratch)
    except ConfigError as exc:
        message = str(exc)
        assert len(message.splitlines()) == 1, repr(message)
        assert message.startswith(f"{scratch}: "), message
        return message[len(str(scratch)) + 2 :]
    finally:
        scratch.unlink()
    return None


@FUZZ
@given(cut=st.integers(0, len(BASE_BYTES)))
def test_truncated_file_loads_or_fails_in_one_line(scratch: Path, cut: int) -> None:
    message = _outcome_file(scratch, BASE_BYTES[:cut])
    if message is None:  # only trailing comments and blank lines were lost
        assert tomllib.loads(BASE_BYTES[:cut].decode()) == BASE_RAW
    _assert_located_or_names_a_key(message)


@FUZZ
@given(
    edits=st.lists(
        st.tuples(st.integers(0, len(BASE_BYTES)), st.binary(min_size=1, max_size=8)),
        min_size=1,
        max_size=4,
    ),
    overwrite=st.booleans(),
)
def test_random_bytes_load_or_fail_in_one_line(
    scratch: Path, edits: list[tuple[int, bytes]], overwrite: bool
) -> None:
    data = bytearray(BASE_BYTES)
    for pos, chunk in edits:
        data[pos : pos + (len(chunk) if overwrite else 0)] = chunk
    _assert_located_or_names_a_key(_outcome_file(scratch, bytes(data)))


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda b: b[:400] + b"\xff\xfe" + b[400:], "not valid UTF-8"),
        (lambda b: b"cycle = 1\n" + b[b.index(b"[daemon]") :], "cycle = 1: must be a table"),
        (lambda b: b.replace(b"coarse_step_px = 4", b"coarse_step_px = " + b"9" * 5000), "line"),
    ],
    ids=["invalid-utf8", "section-as-value", "5000-digit-integer"],
)
def test_cli_check_config_fails_in_one_line(tmp_path: Path, mutate: Any, expected: str) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_bytes(mutate(BASE_BYTES))
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "check-config", "--config", str(bad)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.endswith("\n"), result.stderr
    assert "Traceback" not in result.stderr
    assert expected in result.stderr
    assert result.stdout == ""
