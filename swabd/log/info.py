"""``swabd log info``: what one log holds (docs/logging.md), as JSON-ready data and a table.

:func:`info` reads the file once (through :class:`~swabd.log.reader.LogReader`, so an
unfinished or cut file gives what could be read and a warning line) and summarises it: status,
topics with counts and rates, the phases with their start, duration and cycles, the peak and
mean sampling force, the faults (from the cycle records and ERROR events), deadline misses and
dropped records. :func:`format_info` turns that into the compact human table. Times are
seconds since the first message of the file (log time).
"""

from __future__ import annotations

import itertools
import math
import os
from datetime import UTC, datetime
from typing import Any

from swabd.log.reader import LogError, LogReader, finite_number, payload_object
from swabd.log.schemas import ERROR, LOG_LEVELS
from swabd.log.topics import TOPIC_CYCLE, TOPIC_LOG

_LEVEL_NAMES = {value: name for name, value in LOG_LEVELS.items()}


def _round(value: float | None, digits: int = 6) -> float | None:
    return None if value is None or not math.isfinite(value) else round(value, digits)


def info(path: str | os.PathLike[str]) -> tuple[dict[str, Any], str | None]:
    """The summary of one log (JSON-ready, no NaN) and the warning line (or None)."""
    reader = LogReader(path)
    wanted = [TOPIC_CYCLE, TOPIC_LOG] if reader.complete else None
    segments: list[dict[str, Any]] = []  # phase, start_ns, end_ns, cycles
    peak = None
    peak_ns = 0
    peak_phase = ""
    sample_sum = 0.0
    sample_n = 0
    faults: list[dict[str, Any]] = []
    seen_faults: set[str] = set()
    max_misses = None
    dropped = None
    dropped_bytes = None
    cycle_times: list[int] = []
    for m in reader.messages(wanted):
        if m.topic == TOPIC_CYCLE:
            rec = payload_object(m)
            if rec is None:
                continue
            ns = m.log_time_ns
            cycle_times.append(ns)
            phase = rec.get("phase")
            phase = phase if isinstance(phase, str) and phase else "?"
            if not segments or segments[-1]["phase"] != phase:
                segments.append({"phase": phase, "start_ns": ns, "end_ns": ns, "cycles": 0})
            segments[-1]["end_ns"] = ns
            segments[-1]["cycles"] += 1
            force = finite_number(rec.get("force_n"))
            if force is not None:
                if peak is None or force > peak:
                    peak, peak_ns, peak_phase = force, ns, phase
                if phase == "sample":
                    sample_sum += force
                    sample_n += 1
            new = rec.get("new_fault") or ""
            latched = rec.get("fault") or ""
            for reason in (new, latched):
                if isinstance(reason, str) and reason and reason not in seen_faults:
                    seen_faults.add(reason)
                    faults.append(
                        {"ns": ns, "source": TOPIC_CYCLE, "reason": reason, "phase": phase}
                    )
            misses = finite_number(rec.get("deadline_misses"))
            if misses is not None:
                max_misses = int(misses) if max_misses is None else max(max_misses, int(misses))
            d = finite_number(rec.get("dropped_records"))
            if d is not None:
                dropped = int(d)
            d = finite_number(rec.get("dropped_bytes"))
            if d is not None:
                dropped_bytes = int(d)
        elif m.topic == TOPIC_LOG:
            try:
                event = m.json()
            except (ValueError, LogError):
                continue
            level = event.get("level") if isinstance(event, dict) else None
            if isinstance(level, int) and level >= ERROR:
                faults.append(
                    {
                        "ns": m.log_time_ns,
                        "source": TOPIC_LOG,
                        "reason": str(event.get("message", "")),
                        "level": _LEVEL_NAMES.get(level, str(level)),
                    }
                )
    reader.ensure_complete()
    t0 = reader.start_ns if reader.start_ns is not None else 0

    def rel(ns: int) -> float:
        return round((ns - t0) / 1e9, 6)

    period_ns = 0
    if len(cycle_times) >= 2:
        steps = sorted(b - a for a, b in itertools.pairwise(cycle_times))
        period_ns = steps[len(steps) // 2]
    phases = []
    for i, seg in enumerate(segments):
        end = segments[i + 1]["start_ns"] if i + 1 < len(segments) else seg["end_ns"] + period_ns
        phases.append(
            {
                "phase": seg["phase"],
                "start_s": rel(seg["start_ns"]),
                "duration_s": round((end - seg["start_ns"]) / 1e9, 6),
                "cycles": seg["cycles"],
            }
        )
    duration = reader.duration_s
    topics = []
    for topic in sorted(set(reader.schemas) | set(reader.counts)):
        n = reader.counts.get(topic, 0)
        lo, hi = reader.spans.get(topic, (0, 0))
        span = (hi - lo) / 1e9 if hi > lo else duration
        rate = (n - 1) / span if n >= 2 and span > 0 else None
        topics.append(
            {
                "topic": topic,
                "schema": reader.schemas.get(topic, ""),
                "count": n,
                "rate_hz": _round(rate, 3),
            }
        )
    faults.sort(key=lambda f: f["ns"])
    for f in faults:
        f["time_s"] = rel(f.pop("ns"))
    session = reader.metadata.get("session", {})
    result: dict[str, Any] = {
        "file": reader.path,
        "status": reader.status,
        "indexed": reader.indexed,
        "size_bytes": reader.size,
        "messages": reader.messages_read,
        "start_utc": (
            datetime.fromtimestamp(reader.start_ns / 1e9, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z")
            if reader.start_ns is not None
            else None
        ),
        "duration_s": round(duration, 6),
        "session": dict(session),
        "metadata": sorted(reader.metadata),
        "topics": topics,
        "phases": phases,
        "final_phase": phases[-1]["phase"] if phases else None,
        "peak_force_n": _round(peak),
        "peak_force_time_s": rel(peak_ns) if peak is not None else None,
        "peak_force_phase": peak_phase if peak is not None else None,
        "mean_sample_force_n": _round(sample_sum / sample_n) if sample_n else None,
        "sample_cycles": sample_n,
        "faults": faults,
        "max_deadline_misses": max_misses,
        "dropped_records": dropped,
        "dropped_bytes": dropped_bytes,
        "truncated": reader.status == "truncated",
        "warning": reader.warning,
    }
    return result, reader.warning


def _fmt(value: Any, spec: str, none: str = "-") -> str:
    return none if value is None else format(value, spec)


def format_info(r: dict[str, Any]) -> str:
    """The compact human table of :func:`info`'s result."""
    lines = []
    mode = "indexed" if r["indexed"] else "streamed, no index"
    lines.append(f"file      {r['file']}  ({r['status']}, {mode}, {r['size_bytes']} bytes)")
    lines.append(
        f"start     {r['start_utc'] or '-'}   duration {r['duration_s']:.3f} s   "
        f"messages {r['messages']}"
    )
    s = r["session"]
    if s:
        lines.append("session   " + "  ".join(f"{k} {v}" for k, v in s.items()))
    if r["metadata"]:
        lines.append("metadata  " + ", ".join(r["metadata"]))
    lines.append("")
    width = max([len(t["topic"]) for t in r["topics"]] + [5])
    swidth = max([len(t["schema"]) for t in r["topics"]] + [6])
    lines.append(f"{'topic':<{width}}  {'schema':<{swidth}}  {'count':>7}  {'rate Hz':>8}")
    for t in r["topics"]:
        lines.append(
            f"{t['topic']:<{width}}  {t['schema']:<{swidth}}  {t['count']:>7}  "
            f"{_fmt(t['rate_hz'], '8.2f'):>8}"
        )
    lines.append("")
    if r["phases"]:
        pwidth = max([len(p["phase"]) for p in r["phases"]] + [5])
        lines.append(f"{'phase':<{pwidth}}  {'start s':>8}  {'duration s':>10}  {'cycles':>6}")
        for p in r["phases"]:
            lines.append(
                f"{p['phase']:<{pwidth}}  {p['start_s']:>8.3f}  {p['duration_s']:>10.3f}  "
                f"{p['cycles']:>6}"
            )
    else:
        lines.append(f"phases    none (no {TOPIC_CYCLE} messages)")
    lines.append("")
    if r["peak_force_n"] is not None:
        lines.append(
            f"force     peak {r['peak_force_n']:.3f} N at {r['peak_force_time_s']:.3f} s "
            f"({r['peak_force_phase']})   mean estimate in SAMPLE "
            f"{_fmt(r['mean_sample_force_n'], '.3f')} N ({r['sample_cycles']} cycles: the "
            "estimated force_n over every SAMPLE cycle, press and transfers too; `swabd sim`'s "
            "mean sampling force is the true force during the strokes)"
        )
    else:
        lines.append("force     -")
    if r["faults"]:
        for i, f in enumerate(r["faults"]):
            label = "faults   " if i == 0 else "         "
            lines.append(f"{label} {f['time_s']:8.3f} s  {f['reason']}  [{f['source']}]")
    else:
        lines.append("faults    none")
    lines.append(
        f"deadline misses max {_fmt(r['max_deadline_misses'], 'd')}   "
        f"dropped records {_fmt(r['dropped_records'], 'd')} "
        f"({_fmt(r['dropped_bytes'], 'd')} bytes of frames)"
    )
    return "\n".join(lines)
