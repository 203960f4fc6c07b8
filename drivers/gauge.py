"""A digital force gauge on a serial port (``swabd calibrate force --collect``).

Gauges such as the paper's DYDW-005 send their reading as text lines, continuously or when
their print key is pressed. :meth:`SerialGauge.read_n` drops what arrived before it was called
(an older reading of a load since changed) and returns the first line after that which
matches the configured pattern (a regular expression whose group ``force`` is the number),
times the configured unit, as a magnitude in N; no such line within the timeout is one line
naming the port and the last thing it said.
"""

from __future__ import annotations

import math
import re
import time
from typing import Any

import serial


def compile_pattern(text: str) -> re.Pattern[str]:
    """The line pattern; ValueError (one line) unless it compiles with a ``force`` group."""
    try:
        pattern = re.compile(text)
    except re.error as exc:
        raise ValueError(f"gauge_line_pattern {text!r}: {exc}") from None
    if "force" not in pattern.groupindex:
        raise ValueError(f"gauge_line_pattern {text!r}: needs a group (?P<force>...)")
    return pattern


def parse_gauge_line(line: str, pattern: re.Pattern[str], unit_n: float) -> float | None:
    """The reading of one line in N (its magnitude); None for a line that is not a reading;
    ValueError if the ``force`` group is not a finite number."""
    match = pattern.search(line)
    if match is None:
        return None
    text = match.group("force")
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"gauge line {line.strip()!r}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"gauge line {line.strip()!r}: {text!r} is not finite")
    return abs(value) * unit_n


class SerialGauge:
    """The gauge at ``port`` (see the module docstring); ``link`` replaces the serial port
    (tests)."""

    def __init__(
        self,
        port: str,
        baud: int,
        pattern: str,
        unit_n: float,
        timeout_s: float,
        *,
        link: Any = None,
    ) -> None:
        self.port = port
        self.name = f"serial {port}"
        self._pattern = compile_pattern(pattern)
        self._unit_n = unit_n
        self._timeout_s = timeout_s
        self._link = link if link is not None else serial.Serial(port, baud, timeout=0.1)

    def read_n(self) -> float:
        self._link.reset_input_buffer()  # an older reading: the load has changed since
        end = time.monotonic() + self._timeout_s
        buffer, last = b"", ""
        while time.monotonic() < end:
            buffer += self._link.read(max(1, getattr(self._link, "in_waiting", 0) or 1))
            *lines, buffer = buffer.replace(b"\r", b"\n").split(b"\n")
            for raw in lines:
                line = raw.decode("ascii", "replace").strip()
                if not line:
                    continue
                last = line
                try:
                    value = parse_gauge_line(line, self._pattern, self._unit_n)
                except ValueError as exc:
                    raise ValueError(f"gauge {self.port}: {exc}") from None
                if value is not None:
                    return value
        heard = f"last line {last!r}" if last else "nothing received"
        raise ValueError(
            f"gauge {self.port}: no reading line within {self._timeout_s:g} s ({heard}; "
            "calibration.force_collect.gauge_line_pattern, gauge_baud?)"
        )

    def close(self) -> None:
        self._link.close()
