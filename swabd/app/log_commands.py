"""``swabd log info|plot|export|replay|recover``: the command line of the log package.

The argument parsers, the dispatch and the printing live here, in the app layer, beside the
other commands; :mod:`swabd.log` below stays a library that returns data and raises
:class:`~swabd.core.errors.LogError` (:mod:`swabd.app.cli` prints it on one line, exit 2) and
never parses arguments or prints a result.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Callable
from typing import Any

from swabd.app.registry import loads
from swabd.log.export import export
from swabd.log.info import format_info, info
from swabd.log.plot import plot
from swabd.log.reader import LogError
from swabd.log.recover import recover
from swabd.log.replay import replay
from swabd.log.topics import TOPIC_CYCLE

_COMMANDS = "{info,plot,export,replay,recover}"


def add_parser(sub: Any, add_config: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add ``swabd log`` and its subcommands to the ``swabd`` subparsers ``sub``."""
    log = sub.add_parser("log", help="read MCAP logs: info, plot, export, replay, recover")
    log_sub = log.add_subparsers(dest="log_command", required=True, metavar=_COMMANDS)

    p = log_sub.add_parser("info", help="duration, topics, phases, forces, faults of a log")
    add_config(p)
    p.add_argument("file", help="MCAP log")
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")

    p = log_sub.add_parser("plot", help="force, tactile error, virtual force, velocity, pressures")
    add_config(p)
    p.add_argument("file", help="MCAP log")
    p.add_argument("-o", "--out", required=True, help="output PNG")
    p.add_argument("--width", type=int, default=1400, help="width in pixels (default 1400)")
    p.add_argument("--height", type=int, default=1200, help="height in pixels (default 1200)")

    p = log_sub.add_parser("export", help="one topic as CSV or JSON lines")
    add_config(p)
    p.add_argument("file", help="MCAP log")
    p.add_argument(
        "--topic", default=TOPIC_CYCLE, help=f"topic (default {TOPIC_CYCLE}: one row per cycle)"
    )
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--csv", dest="fmt", action="store_const", const="csv", help="CSV (default)")
    fmt.add_argument("--jsonl", dest="fmt", action="store_const", const="jsonl", help="JSON lines")
    p.add_argument("--keep-data", action="store_true", help="CSV: keep base64 image data")
    p.add_argument("-o", "--out", help="output file (default: stdout)")

    p = log_sub.add_parser(
        "replay", help="re-run the logged inputs through the cycle and compare the outputs"
    )
    p.add_argument("file", help="the MCAP log")
    p.add_argument("--json", action="store_true", help="last line: one JSON report")
    p.add_argument(
        "--from-pixels",
        action="store_true",
        help="also re-run contact extraction on the logged lossless frames",
    )
    p.add_argument("--cycles", type=int, default=0, help="stop after N cycles (0: all)")
    add_config(p)

    p = log_sub.add_parser(
        "recover", help="recover an unfinished MCAP file into NAME.recovered.mcap"
    )
    p.add_argument("file", help="the MCAP file (kept unchanged)")
    p.add_argument("-o", "--output", help="output file (default: NAME.recovered.mcap)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_config(p)


def run_cli(args: argparse.Namespace) -> int:
    """Run ``swabd log <args.log_command>``; bad input raises :class:`LogError` (replay also
    a ConfigError or DataError from the log's metadata) for the caller to print."""
    command = args.log_command
    if command == "replay":
        return _replay(args)
    if command == "recover":
        return _recover(args)
    try:
        return {"info": _info, "plot": _plot, "export": _export}[command](args)
    except BrokenPipeError:  # `swabd log info|export ... | head`: not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def _info(args: argparse.Namespace) -> int:
    result, warning = info(args.file)
    if warning:
        print(warning, file=sys.stderr)
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        print(format_info(result))
    sys.stdout.flush()
    return 0


def _plot(args: argparse.Namespace) -> int:
    warning = plot(args.file, args.out, args.width, args.height)
    if warning:
        print(warning, file=sys.stderr)
    print(f"{args.out}: written")
    sys.stdout.flush()
    return 0


def _export(args: argparse.Namespace) -> int:
    fmt = args.fmt or "csv"
    if args.out:
        # written under a temporary name and renamed: a failed export leaves no partial file
        tmp = f"{args.out}.part"
        try:
            with open(tmp, "w", newline="", encoding="utf-8") as f:
                _, notes = export(args.file, args.topic, fmt, f, args.keep_data)
            os.replace(tmp, args.out)
        except OSError as exc:
            raise LogError(f"{args.out}: cannot write ({exc.strerror or exc})") from None
        finally:
            with contextlib.suppress(OSError):
                os.remove(tmp)
    else:
        _, notes = export(args.file, args.topic, fmt, sys.stdout, args.keep_data)
        sys.stdout.flush()
    for line in notes:
        print(line, file=sys.stderr)
    return 0


def _replay(args: argparse.Namespace) -> int:
    """Exit 0 when the replay is bit-identical, 1 when any field differs (the first divergent
    cycle, its fields and the class of the cause printed); the logged configuration is
    validated by the registry's :func:`~swabd.app.registry.loads`."""
    report = replay(args.file, loads, from_pixels=args.from_pixels, max_cycles=args.cycles)
    first = report.first
    result = {
        "cycles": report.cycles,
        "fields_per_cycle": report.fields,
        "inputs": report.inputs,
        "max_difference": report.max_difference,
        "worst_field": report.worst_field or None,
        "worst_cycle": report.worst_cycle if report.worst_cycle >= 0 else None,
        "mismatched_fields": report.mismatches,
        "identical": report.identical,
        "first_divergence": None
        if first is None
        else {
            "cycle": first.cycle,
            "time_s": first.time_s,
            "fields": [{"field": k, "recorded": a, "replayed": b} for k, a, b in first.fields],
            "cause": first.cause,
            "expected": first.expected,
            "detail": first.detail,
        },
    }
    if args.json:
        print(json.dumps(result, default=str))
        return 0 if report.identical else 1
    verdict = "bit-identical" if report.identical else "DIFFERENT"
    inputs = f", {report.inputs} daemon inputs replayed" if report.inputs else ""
    print(f"replayed {report.cycles} cycles x {report.fields} fields{inputs}: {verdict}")
    if first is not None:
        kind = "an expected difference" if first.expected else "a REGRESSION"
        print(f"first divergence at cycle {first.cycle} (time_s {first.time_s:.3f}): {kind}")
        print(f"  cause {first.cause}: {first.detail}")
        for key, recorded, replayed in first.fields[:_SHOWN_FIELDS]:
            print(f"  {key}: recorded {recorded!r}, replayed {replayed!r}")
        if len(first.fields) > _SHOWN_FIELDS:
            print(f"  ... and {len(first.fields) - _SHOWN_FIELDS} more fields (--json: all)")
    if not report.identical:
        print(f"from there on: largest numeric difference {report.max_difference:g}", end="")
        if report.worst_field:
            print(f" ({report.worst_field} at cycle {report.worst_cycle})", end="")
        print()
        for key, count in sorted(report.mismatches.items()):
            print(f"  {key}: differs in {count} cycles")
    return 0 if report.identical else 1


#: the first divergent cycle's fields printed (all of them with --json)
_SHOWN_FIELDS = 12


def _recover(args: argparse.Namespace) -> int:
    report = recover(args.file, args.output)
    if args.json:
        print(
            json.dumps(
                {
                    "source": str(report.source),
                    "output": None if report.output is None else str(report.output),
                    "complete": report.complete,
                    "messages": report.messages,
                    "chunks": report.chunks,
                    "metadata": report.metadata,
                    "stopped_at": report.stopped_at,
                    "size": report.size,
                    "reason": report.reason,
                }
            )
        )
    else:
        print(report.summary())
    return 0
