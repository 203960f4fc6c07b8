"""``swabd ctl``'s command line, apart from the rest of ``swabd``'s so an operator's command
starts in a fraction of the time (:mod:`swabd.app.entry` dispatches to it before the whole
command line, with every driver and the simulator, is imported: ~1 s of CPU per call that a
polling operator would take from the daemon on a 2-core robot PC).

The configuration: ``--socket PATH`` alone reads none; else the one found as every command
finds it (``--config``, ``$SWABD_CONFIG``, ``./config.toml``, ``/etc/swabd/config.toml``:
:func:`swabd.app.install_paths.find_config`), of which only ``[control]`` is read and checked
(the daemon checks the whole file); with none anywhere, the unit's socket
/run/swabd/control.sock.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from swabd.app import install_paths
from swabd.app.ctl import (
    COMMANDS,
    NO_CONFIG_TIMEOUT_S,
    START_MODES,
    ControlClient,
    ControlSettings,
    run_cli,
)
from swabd.core.config import ConfigError, Sections, load


@dataclass(frozen=True, eq=False)
class ClientSections(Sections):
    """The one section a client reads."""

    control: ControlSettings


def add_arguments(ctl: argparse.ArgumentParser) -> None:
    """The options of ``swabd ctl`` (also on ``swabd``'s full parser)."""
    ctl.add_argument(
        "--config",
        help="configuration file (TOML); default $SWABD_CONFIG, ./config.toml, "
        f"{install_paths.CONFIG_PATH}",
    )
    ctl.add_argument("cmd", choices=COMMANDS, help="the command")
    ctl.add_argument("--reason", help="one line recorded with the command")
    ctl.add_argument(
        "--mode",
        choices=START_MODES,
        help="start: sampling (default) or compliance (a hand guides the swab; no patient)",
    )
    ctl.add_argument("--json", action="store_true", help="print the reply as JSON")
    ctl.add_argument(
        "--socket", help="the daemon's control socket (no configuration is read without --config)"
    )
    ctl.add_argument(
        "--yes", action="store_true", help="reset: clear a latched fault without asking"
    )


def client(args: argparse.Namespace) -> ControlClient:
    """The client ``swabd ctl`` talks through (module docstring)."""
    config = args.config if args.socket else install_paths.find_config(args.config)
    if config is None:
        return ControlClient(args.socket or install_paths.SOCKET_PATH, NO_CONFIG_TIMEOUT_S)
    settings = load(config, ClientSections, None).control
    if args.socket:
        settings = dataclasses.replace(settings, socket_path=args.socket)
    return ControlClient.from_settings(settings)


def run(args: argparse.Namespace) -> int:
    """``swabd ctl`` with parsed ``args``; exit status (docs: systemd/README.md)."""
    if args.mode is not None and args.cmd != "start":
        print("swabd: ctl: --mode is only for start", file=sys.stderr)
        return 2
    try:
        talk = client(args)
    except ConfigError as exc:
        print(f"swabd: {exc}", file=sys.stderr)
        return 2
    ask = input if sys.stdin.isatty() and not args.json else None
    return run_cli(talk, args.cmd, args.reason, args.json, args.mode, args.yes, ask)


def main(argv: Sequence[str] | None = None) -> int:
    """``swabd ctl ARGS`` (``argv`` without the leading ``ctl``)."""
    parser = argparse.ArgumentParser(
        prog="swabd ctl", description="operator commands to the running daemon"
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))
