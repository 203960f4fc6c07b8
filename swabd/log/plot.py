"""``swabd log plot``: one PNG of a log's cycle records (docs/logging.md).

Six panels over log time: contact force (with the soft and hard limits), tactile error
(measured - target), virtual force, commanded velocity, the two pressures, and the loop's
timing (the cycle's compute, the whole daemon cycle, the wake-up after the deadline, the
deadline misses), each over bands coloured by phase. Every change of the latched fault (a
supervisor fault with its code, an operator abort, the start-up latch), every further fault,
every escalation and every operator command is a vertical line through all panels, labelled
with its reason on the force panel; each SAFE_RETRACT and HOLD band is labelled with the
latched fault that caused it, and the sampling areas with their names. :func:`plot_data`
builds all of it (what the tests check); :func:`plot` draws it. An unfinished or cut file is
plotted as far as it can be read (:class:`~swabd.log.reader.LogReader`), with the reader's
warning line.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swabd.control.sequencer import Phase
from swabd.log.reader import LogError, LogReader, finite_number, payload_object
from swabd.log.topics import TOPIC_CYCLE, TOPIC_LOG

_PLOT_FIELDS = (
    "force_n",
    "soft_limit_n",
    "hard_limit_n",
    *(f"tactile_{a}_px" for a in "xyz"),
    *(f"target_tactile_{a}_px" for a in "xyz"),
    *(f"virtual_force_{a}_n" for a in "xyz"),
    *(f"cmd_v{a}_mps" for a in "xyz"),
    "gripper_kpa",
    "sensor_kpa",
    "t_total_us",  # the cycle's own stages
    "t_late_us",  # the wake-up after the deadline (the loop's period error; daemon logs)
    "t_prev_cycle_us",  # the previous daemon cycle's whole body (daemon logs)
    "deadline_misses",
)
#: the phases whose bands say why they were entered (the latched fault)
_FAULT_PHASES = (Phase.SAFE_RETRACT.value, Phase.HOLD.value)


_XYZ = tuple(enumerate("xyz"))
_DPI = 100  # the size is asked for in pixels; dots per inch only scale the fonts


@dataclass(frozen=True)
class Mark:
    """A vertical line: ``kind`` fault, abort, latch (the start-up latch), escalation or
    operator (a command, accepted or refused), at ``t_s``, labelled ``label``."""

    t_s: float
    kind: str
    label: str


@dataclass(frozen=True)
class Band:
    """A run of cycles in one phase; ``why``: for SAFE_RETRACT and HOLD, the latched fault
    (its code and reason) that the run was in, else ""."""

    phase: str
    start_s: float
    end_s: float
    why: str = ""


@dataclass(frozen=True)
class AreaSpan:
    """A run of SAMPLE cycles on one sampling area (left, right, middle ...)."""

    area: str
    start_s: float
    end_s: float


@dataclass(frozen=True)
class DeadlineMiss:
    """A run of cycles after missed deadlines from ``t_s``: at most ``misses`` in a row."""

    t_s: float
    misses: int


@dataclass
class PlotData:
    series: dict[str, Any]
    bands: list[Band]
    marks: list[Mark]
    areas: list[AreaSpan]
    misses: list[DeadlineMiss]
    period_s: float


def _text(rec: dict[str, Any], key: str) -> str:
    value = rec.get(key)
    return value if isinstance(value, str) else ""


def _fault_label(code: str, reason: str) -> str:
    return f"{code}: {reason}" if code else reason


def cycle_series(reader: LogReader) -> dict[str, Any]:
    """The plotted cycle fields as float arrays (NaN where null), ``t_s``, ``phase``,
    ``area``, the latched fault per cycle (``latched``: "code: reason", "" none), the marks
    (:class:`Mark`) and the supervisor's new faults (``faults``: (t_s, reason))."""
    times: list[int] = []
    phases: list[str] = []
    areas: list[str] = []
    latched: list[str] = []
    faults: list[tuple[int, str]] = []
    marks: list[tuple[int, str, str]] = []
    cols: dict[str, list[float]] = {k: [] for k in _PLOT_FIELDS}
    nan = float("nan")
    last_latch = last_code = ""
    for m in reader.messages([TOPIC_CYCLE, TOPIC_LOG]):
        rec = payload_object(m)
        if rec is None:
            continue
        if m.topic == TOPIC_LOG:
            text = _text(rec, "message")
            if text.startswith("operator "):  # the daemon's record of each command
                marks.append((m.log_time_ns, "operator", text.removeprefix("operator ")))
            continue
        times.append(m.log_time_ns)
        phase = rec.get("phase")
        phases.append(phase if isinstance(phase, str) and phase else "?")
        areas.append(_text(rec, "area"))
        reason, new_fault = _text(rec, "fault"), _text(rec, "new_fault")
        code = _text(rec, "latched_code")
        if not code and reason:  # logs before latched_code: the code it latched with
            code = _text(rec, "fault_code") if reason == new_fault else last_code
        last_code = code
        latch = _fault_label(code, reason)
        latched.append(latch)
        new_latch = bool(latch) and latch != last_latch
        if new_latch:
            # latched in the first cycle: before the loop ran (the previous run's latch)
            kind = "abort" if code == "operator" else "latch" if len(times) == 1 else "fault"
            marks.append((m.log_time_ns, kind, latch))
        if new_fault:
            faults.append((m.log_time_ns, new_fault))
            if not (new_latch and new_fault == reason):  # one the latch mark does not show
                label = _fault_label(_text(rec, "fault_code"), new_fault)
                marks.append((m.log_time_ns, "fault", label))
        escalation = _text(rec, "escalation")
        if escalation:
            label = _fault_label(_text(rec, "escalation_code"), escalation)
            marks.append((m.log_time_ns, "escalation", label))
        last_latch = latch
        for k, col in cols.items():
            v = finite_number(rec.get(k))
            col.append(nan if v is None else v)
    reader.ensure_complete()
    t0 = reader.start_ns if reader.start_ns is not None else (times[0] if times else 0)
    out: dict[str, Any] = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    out["t_s"] = (np.asarray(times, dtype=np.int64) - t0) / 1e9
    out["phase"] = phases
    out["area"] = areas
    out["latched"] = latched
    out["faults"] = [((ns - t0) / 1e9, reason) for ns, reason in faults]
    out["marks"] = [Mark((ns - t0) / 1e9, kind, label) for ns, kind, label in marks]
    return out


def plot_data(reader: LogReader) -> PlotData:
    """What :func:`plot` draws: the series, the phase bands (with why for SAFE_RETRACT and
    HOLD), the marks, the sampling areas and the deadline misses."""
    s = cycle_series(reader)
    t = s["t_s"]
    if len(t) == 0:
        raise LogError(f"{reader.path}: no {TOPIC_CYCLE} messages to plot")
    period = float(_median_step(t))
    n = len(t)

    def runs(values: list[Any]) -> list[tuple[int, int]]:
        """(first, end) index ranges of equal consecutive values."""
        out, start = [], 0
        for i in range(1, n + 1):
            if i == n or values[i] != values[start]:
                out.append((start, i))
                start = i
        return out

    def end_s(i: int) -> float:
        return float(t[i]) if i < n else float(t[-1]) + period

    bands = []
    for a, b in runs(s["phase"]):
        phase = s["phase"][a]
        why = s["latched"][a] if phase in _FAULT_PHASES else ""
        bands.append(Band(phase, float(t[a]), end_s(b), why))
    sampling = [
        area if phase == Phase.SAMPLE.value else ""
        for phase, area in zip(s["phase"], s["area"], strict=True)
    ]
    areas = [AreaSpan(sampling[a], float(t[a]), end_s(b)) for a, b in runs(sampling) if sampling[a]]
    missed = [str(int(m)) if m > 0 else "" for m in s["deadline_misses"]]
    misses = [  # each run of late cycles, with its longest count of consecutive misses
        DeadlineMiss(float(t[a]), int(np.nanmax(s["deadline_misses"][a:b])))
        for a, b in runs([bool(m) for m in missed])
        if missed[a]
    ]
    return PlotData(s, bands, list(s["marks"]), areas, misses, period)


#: phase band colours (ColorBrewer Paired; drawn at alpha 0.25); faults are red. Every Phase
#: has one (tests/test_log_tools.py); "?" marks a record without a readable phase.
PHASE_COLOURS: dict[Phase, str] = {
    Phase.IDLE: "#bdbdbd",
    Phase.PREPARE: "#a6cee3",
    Phase.GRIP: "#b2df8a",
    Phase.LOCATE: "#fdbf6f",
    Phase.APPROACH: "#cab2d6",
    Phase.INSERT: "#ffff99",
    Phase.SAMPLE: "#33a02c",
    Phase.RETRACT: "#1f78b4",
    Phase.DONE: "#6a3d9a",
    Phase.SAFE_RETRACT: "#fb9a99",
    Phase.HOLD: "#e31a1c",
    Phase.COMPLY: "#b15928",  # Paired's brown: orange is the soft limit's line
}


def _phase_colours() -> dict[str, str]:
    """By the phase names the log holds."""
    return {**{phase.value: colour for phase, colour in PHASE_COLOURS.items()}, "?": "#ffffff"}


def plot(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    width_px: int,
    height_px: int,
) -> str | None:
    """Write the PNG; returns the warning line for an incomplete file (or None)."""
    dpi = _DPI
    try:
        # imported here, not at the top: pyplot adds 0.7-2 s to start-up (python -X importtime
        # on the 2-core dev machine), which info, export, sim and run would pay for nothing
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Patch
    except ImportError:
        raise LogError(
            "swabd log plot needs matplotlib: pip install 'matplotlib>=3.7,<4'"
        ) from None
    if width_px < 200 or height_px < 200:
        raise LogError(f"plot size {width_px}x{height_px} px is too small (at least 200x200)")
    reader = LogReader(path)
    data = plot_data(reader)
    s, t, period = data.series, data.series["t_s"], data.period_s

    colours = _phase_colours()
    fig, axes = plt.subplots(
        6,
        1,
        sharex=True,
        figsize=(width_px / dpi, height_px / dpi),
        dpi=dpi,
        layout="constrained",
        height_ratios=[1.4, 1, 1, 1, 1, 1],
    )
    panels = [
        ("contact force, N", [("force_n", "force_n", "C0", "-")]),
        (
            "tactile error, px",
            [(f"tactile_{a}", f"{a}: tactile - target", f"C{i}", "-") for i, a in enumerate("xyz")],
        ),
        (
            "virtual force, N",
            [(f"virtual_force_{a}_n", f"virtual_force_{a}_n", f"C{i}", "-") for i, a in _XYZ],
        ),
        (
            "commanded velocity, mm/s",
            [(f"cmd_v{a}_mps", f"cmd_v{a}", f"C{i}", "-") for i, a in enumerate("xyz")],
        ),
        (
            "pressure, kPa",
            [("gripper_kpa", "gripper_kpa", "C0", "-"), ("sensor_kpa", "sensor_kpa", "C1", "-")],
        ),
        (
            "loop timing, ms",
            [
                ("t_total_us", "cycle compute (stages)", "C0", "-"),
                ("t_prev_cycle_us", "daemon cycle (all its work)", "C2", "-"),
                ("t_late_us", "wake-up after deadline", "C1", "-"),
            ],
        ),
    ]
    mark_colours = {
        "fault": "red",
        "abort": "darkorange",
        "latch": "purple",
        "escalation": "darkred",
        "operator": "black",
    }
    for ax, (ylabel, lines) in zip(axes, panels, strict=True):
        for band in data.bands:
            ax.axvspan(
                band.start_s,
                band.end_s,
                color=colours.get(band.phase, colours["?"]),
                alpha=0.25,
                lw=0,
            )
        for key, label, colour, style in lines:
            if key.startswith("tactile_") and not key.endswith("_px"):
                axis = key[-1]
                y = s[f"tactile_{axis}_px"] - s[f"target_tactile_{axis}_px"]
            elif key == "t_prev_cycle_us":  # the previous cycle's: drawn where it ran
                y = np.append(s[key][1:], np.nan) / 1e3
            elif key.startswith("t_"):
                y = s[key] / 1e3
            else:
                y = s[key] * (1000.0 if key.startswith("cmd_v") else 1.0)
            if (y == y).any():  # not all NaN (a simulation has no loop timing)
                ax.plot(t, y, color=colour, ls=style, lw=1.0, label=label)
        for mark in data.marks:
            ax.axvline(mark.t_s, color=mark_colours.get(mark.kind, "red"), lw=1.2, ls="-")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    force_ax, timing_ax = axes[0], axes[-1]
    for key, colour in (("soft_limit_n", "orange"), ("hard_limit_n", "red")):
        y = s[key]
        if (y == y).any():
            force_ax.plot(t, y, color=colour, ls="--", lw=1.2, label=key)
    for i, mark in enumerate(data.marks):  # the reasons, staggered so neighbours stay legible
        force_ax.annotate(
            f"{mark.kind}: {mark.label}",
            (mark.t_s, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(3, -10 - 10 * (i % 6)),
            textcoords="offset points",
            ha=_side(mark.t_s, t, period),
            color=mark_colours.get(mark.kind, "red"),
            fontsize="x-small",
        )
    for area in data.areas:
        force_ax.annotate(
            f"area {area.area}",
            ((area.start_s + area.end_s) / 2, 0.02),
            xycoords=("data", "axes fraction"),
            ha="center",
            fontsize="small",
            color="#1b5e20",
        )
        force_ax.axvline(area.start_s, color="#1b5e20", lw=0.8, ls=":")
    why_ax, shown, k = axes[1], "", 0
    for band in data.bands:  # a fault band's cause, once per latch (HOLD after SAFE_RETRACT)
        if band.why and band.why != shown:
            shown, k = band.why, k + 1
            why_ax.annotate(
                f"{band.phase}: {band.why}",
                (band.start_s, 0.04 + 0.1 * (k % 3)),  # staggered: neighbours stay legible
                xycoords=("data", "axes fraction"),
                ha=_side(band.start_s, t, period),
                fontsize="x-small",
                color="#7f0000",
            )
    if data.misses:
        timing_ax.plot(
            [m.t_s for m in data.misses],
            [0.0] * len(data.misses),
            "v",
            color="red",
            label="deadline missed (consecutive count)",
        )
        for miss in data.misses:
            timing_ax.annotate(
                str(miss.misses),
                (miss.t_s, 0.0),
                xytext=(2, 4),
                textcoords="offset points",
                color="red",
                fontsize="x-small",
            )
    timing_ax.axhline(period * 1e3, color="grey", ls="--", lw=0.8, label="period")
    for ax in axes[1:]:
        if ax.get_legend_handles_labels()[0]:  # a panel with no data (e.g. loop timing in a
            ax.legend(loc="upper right", fontsize="x-small", ncol=4, framealpha=0.8)  # sim)
    force_ax.legend(loc="center right", fontsize="x-small", framealpha=0.8)  # under the marks
    axes[-1].set_xlabel("time since start of log, s")
    axes[-1].set_xlim(float(t[0]), float(t[-1]) + period)
    seen = list(dict.fromkeys(band.phase for band in data.bands))
    handles = [Patch(color=colours.get(p, colours["?"]), alpha=0.5, label=p) for p in seen]
    fig.legend(
        handles=handles,
        loc="outside lower center",
        ncol=len(handles),  # one row: the phases of this log
        title="phase",
        fontsize="small",
    )
    title = f"{Path(reader.path).name} ({reader.status}), {reader.duration_s:.2f} s"
    fig.suptitle(title)
    save_png(plt, fig, out, dpi, lambda why: LogError(f"{out}: cannot write ({why})"))
    return reader.warning


def save_png(
    plt: Any, fig: Any, out: str | os.PathLike[str], dpi: int, error: Callable[[str], Exception]
) -> None:
    """Write ``fig`` as a PNG and close it; an OS error is ``error(why)``, one line."""
    try:
        fig.savefig(out, dpi=dpi, format="png")
    except OSError as exc:
        raise error(str(exc.strerror or exc)) from None
    finally:
        plt.close(fig)


def _side(t_s: float, t: Any, period: float) -> str:
    """A label's alignment: to the left of its line in the last third (it stays in the plot)."""
    span = float(t[-1]) + period - float(t[0])
    return "right" if t_s - float(t[0]) > 2 * span / 3 else "left"


def _median_step(t: Any) -> float:
    if len(t) < 2:
        return 0.008
    return float(np.median(np.diff(t)))
