"""``swabd log export``: one topic of a log as CSV or JSON lines (docs/logging.md).

CSV flattens nested payloads into dotted columns and elides image bytes unless asked; JSON
lines keep each payload as logged. An unfinished or cut file is exported as far as it can be
read (:class:`~swabd.log.reader.LogReader`), with the reader's warning line.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterator
from typing import IO, Any

from swabd.log.reader import LogError, LogMessage, LogReader

ENVELOPE = ("log_time_ns", "sequence")


def flatten(obj: Any, prefix: str = "", out: dict[str, Any] | None = None) -> dict[str, Any]:
    """Nested objects -> dotted keys; lists stay values (CSV writes them as JSON)."""
    out = {} if out is None else out
    if isinstance(obj, dict):
        for k, v in obj.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                flatten(v, key, out)
            else:
                out[key] = v
    else:
        out[prefix or "value"] = obj
    return out


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict | list):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def _is_image(schema: str) -> bool:
    return schema.endswith("Image")


def export(
    path: str | os.PathLike[str],
    topic: str,
    fmt: str,
    out: IO[str],
    keep_image_data: bool,
) -> tuple[int, list[str]]:
    """Write one row per message of ``topic`` to ``out``.

    CSV: columns ``log_time_ns``, ``sequence``, then the union of the (flattened, dotted)
    payload keys in first-seen order; image ``data`` is elided (``<N bytes elided>``) unless
    ``keep_image_data``. JSONL: one object per line, ``log_time_ns``, ``sequence`` and the
    payload's own keys (nested as logged). Returns (rows, stderr lines).
    """
    if fmt not in ("csv", "jsonl"):
        raise LogError(f"unknown export format {fmt!r} (csv or jsonl)")
    reader = LogReader(path)
    notes: list[str] = []
    if reader.complete and topic not in reader.schemas:
        raise LogError(_no_topic(reader, topic))

    def payloads() -> Iterator[tuple[LogMessage, Any]]:
        for m in reader.messages([topic]):
            try:
                yield m, m.json()
            except ValueError as exc:
                raise LogError(
                    f"{reader.path}: {topic} message at {m.log_time_ns} ns is not JSON ({exc})"
                ) from None

    rows = 0
    if fmt == "jsonl":
        for m, payload in payloads():
            row = {"log_time_ns": m.log_time_ns, "sequence": m.sequence}
            if isinstance(payload, dict):
                row.update(payload)
            else:
                row["value"] = payload
            out.write(json.dumps(row, separators=(",", ":")) + "\n")
            rows += 1
    else:
        # pass 1: the columns (union of keys, first-seen order); pass 2: the rows
        columns: dict[str, None] = dict.fromkeys(ENVELOPE)
        image = False
        for m, payload in payloads():
            image = image or _is_image(m.schema)
            columns.update(dict.fromkeys(flatten(payload)))
        if topic not in reader.schemas:
            raise LogError(_no_topic(reader, topic))
        elided = 0
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(list(columns))
        for m, payload in payloads():
            flat = flatten(payload)
            if image and not keep_image_data and isinstance(flat.get("data"), str):
                nbytes = len(flat["data"]) * 3 // 4 - flat["data"][-2:].count("=")
                flat["data"] = f"<{nbytes} bytes elided>"
                elided += 1
            flat["log_time_ns"] = m.log_time_ns
            flat["sequence"] = m.sequence
            writer.writerow([_cell(flat.get(c)) for c in columns])
            rows += 1
        if elided:
            notes.append(
                f"swabd: {topic}: image data elided in {elided} CSV rows "
                "(--keep-data or --jsonl for the bytes)"
            )
    if topic not in reader.schemas:
        raise LogError(_no_topic(reader, topic))
    if reader.warning:
        notes.append(reader.warning)
    return rows, notes


def _no_topic(reader: LogReader, topic: str) -> str:
    known = ", ".join(sorted(reader.schemas)) or "none"
    return f"{reader.path}: no topic {topic} (topics: {known})"
