"""The `swabd` command.

Every subcommand takes ``--config PATH``; without it the configuration is ``$SWABD_CONFIG``, else
``./config.toml``, else the installed ``/etc/swabd/config.toml``
(:func:`swabd.app.install_paths.find_config`). Bad input never ends in
a traceback: every :class:`~swabd.core.errors.SwabdError` prints its one line as ``swabd: LINE``
and exits with its status (:data:`~swabd.core.errors.EXIT_STATUS`: 2 for a configuration, data or
log error or a device missing at ``swabd run`` start (a StartupError: one line per device), 1
for a device that failed). Anything else is a bug in swabd and surfaces as one:
its traceback, exit 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from swabd.app import ctl_cli, install_paths, log_commands, sim_serve
from swabd.app.bench import run_cli as bench_cli
from swabd.app.calibrate import add_parser as add_calibrate
from swabd.app.calibrate import run_cli as calibrate_cli
from swabd.app.check_config import run_cli as check_config_cli
from swabd.app.console import ConsoleConfig
from swabd.app.console import run_cli as console_cli
from swabd.app.daemon import run_cli as daemon_cli
from swabd.app.locate import add_parser as add_locate
from swabd.app.locate import run_cli as locate_cli
from swabd.app.locator_service import add_parser as add_locator
from swabd.app.locator_service import run_cli as locator_cli
from swabd.app.loopback import run_cli as loopback_cli
from swabd.app.registry import Config, load, load_sections
from swabd.app.soak import run_cli as soak_cli
from swabd.app.tactile import add_parser as add_tactile
from swabd.app.tactile import run_cli as tactile_cli
from swabd.core.config import ConfigError
from swabd.core.errors import DataError, SwabdError, exit_status
from swabd.evaluation.compliance import run_cli as compliance_cli
from swabd.evaluation.simulate import run_cli as sim_cli
from swabd.evaluation.sweep import run_cli as sweep_cli
from swabd.sensing.tactile import EXTRACTORS
from swabd.sensing.tactile_fcn import check_model


def _add_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        help="configuration file (TOML); default $SWABD_CONFIG, ./config.toml, "
        f"{install_paths.CONFIG_PATH}",
    )


def check_config(config: Config) -> None:
    """The checks the loader leaves to this layer, because they read files the configuration
    names: the FCN model loads. Every command that loads the whole configuration runs them, so
    a bad model path is one line naming the key before any device opens (ConfigError)."""
    try:
        check_model(config.tactile)
    except ConfigError as exc:
        raise ConfigError(f"{config.path}: tactile: {exc}") from None


def _load(path: str) -> Config:
    """The whole configuration at ``path``, loaded and checked (:func:`check_config`)."""
    config = load(path)
    check_config(config)
    return config


def _console(args: argparse.Namespace) -> int:
    """``swabd console``: its sections of the configuration, with the command line's overrides."""
    config = load_sections(args.config, ConsoleConfig)
    if args.control_socket:
        config = config.replace("control", socket_path=args.control_socket)
    if args.live_socket:
        config = config.replace("live", socket_path=args.live_socket)
    if args.port is not None:
        config = config.replace("console", port=args.port)
    if args.foxglove_port is not None:
        config = config.replace("console", foxglove=True, foxglove_port=args.foxglove_port)
    return console_cli(config, args.hash_token)


def _sweep(args: argparse.Namespace) -> int:
    """``swabd sim --sweep``: the options it cannot be combined with refused in one line."""
    if not args.sweep:
        raise DataError("--plot draws a sweep: give --sweep KEY=START:STOP:STEP too")
    other = [
        name
        for name, given in (
            ("--faults", bool(args.faults)),
            ("--log", args.log is not None),
            ("--scenario compliance", args.scenario != "sampling"),
        )
        if given
    ]
    if other:
        raise DataError(f"--sweep cannot be combined with {other[0]}")
    return sweep_cli(
        _load(args.config),
        args.sweep,
        args.episodes,
        args.seed,
        args.jobs,
        args.json,
        args.plot,
        check_config,
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swabd", description="Visuo-tactile throat-swab sampling controller"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="run seeded samplings against the simulated patient")
    _add_config(sim)
    sim.add_argument("--episodes", type=int, default=1, help="number of episodes (default 1)")
    sim.add_argument("--seed", type=int, default=1, help="base seed (default 1)")
    sim.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core)")
    sim.add_argument("--json", action="store_true", help="last stdout line: one JSON summary")
    sim.add_argument("--log", help="write an MCAP log (one file per episode)")
    sim.add_argument(
        "--faults",
        default="",
        help="inject faults: 'all' or a comma list of kinds; --episodes episodes per kind",
    )
    sim.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY=START:STOP:STEP",
        help="robustness map: a dotted config key over a range (STOP included) or a list "
        "KEY=A,B,C; once or twice (a grid); --episodes episodes per point",
    )
    sim.add_argument("--plot", metavar="FILE.png", help="--sweep: draw the map into FILE.png")
    sim.add_argument(
        "--scenario",
        choices=("sampling", "compliance"),
        default="sampling",
        help="sampling (default) or compliance: scripted touches in six directions",
    )

    add_calibrate(sub, _add_config)  # reference, force, grip

    run = sub.add_parser("run", help="the daemon: real drivers, the 125 Hz loop, the operator")
    _add_config(run)
    run.add_argument("--devices", help="device paths from `swabd sim-serve` (JSON file)")
    run.add_argument("--control-socket", help="override [control] socket_path")
    run.add_argument("--log-dir", help="override [daemon] log_dir")
    run.add_argument("--live-socket", help="override [live] socket_path (the live feed)")

    con = sub.add_parser("console", help="the operator console (web page) beside the daemon")
    _add_config(con)
    con.add_argument("--control-socket", help="override [control] socket_path")
    con.add_argument("--live-socket", help="override [live] socket_path")
    con.add_argument("--port", type=int, help="override [console] port")
    con.add_argument("--foxglove-port", type=int, help="serve Foxglove on this port (0: any)")
    con.add_argument(
        "--hash-token",
        action="store_true",
        help="print the [console] token_hash of the token read from stdin, then exit",
    )

    sim_serve.add_parser(sub, _add_config)

    loop = sub.add_parser("loopback", help="one real-time sampling: swabd sim-serve + swabd run")
    _add_config(loop)
    loop.add_argument("--seed", type=int, default=1, help="patient seed (default 1)")
    loop.add_argument("--timeout", type=float, default=60.0, help="longest sampling, s")
    loop.add_argument("--json", action="store_true", help="print the result as JSON")
    loop.add_argument(
        "--pumps",
        choices=("emulator", "firmware"),
        default="emulator",
        help="pump MCU behind the link: the Python emulator or the real firmware in simavr",
    )

    soak = sub.add_parser("soak", help="loopback sampling after sampling for M minutes")
    _add_config(soak)
    soak.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    soak.add_argument("--seed", type=int, default=1, help="patient seed (default 1)")
    soak.add_argument("--samplings", type=int, default=0, help="stop after N (0: no limit)")
    soak.add_argument("--json", action="store_true", help="only the JSON line")

    bench = sub.add_parser("bench", help="benchmarks that print numbers")
    _add_config(bench)
    bench.add_argument(
        "what",
        choices=("cycle", "loop", "arm-lag"),
        help="cycle: compute time; loop: period error; arm-lag: the arm's following lag",
    )
    bench.add_argument("--seconds", type=float, default=10.0, help="loop: seconds per run")
    bench.add_argument("--cycles", type=int, default=5000, help="at least this many cycles")
    bench.add_argument("--seed", type=int, default=1, help="base seed (default 1)")
    bench.add_argument("--json", action="store_true", help="only the JSON line")
    bench.add_argument(
        "--live",
        action="store_true",
        help="loop: also a run with the live feed, a console and a Foxglove client connected",
    )
    bench.add_argument(
        "--extractor",
        choices=EXTRACTORS,
        help="contact extractor (default: [tactile] extractor)",
    )

    ctl = sub.add_parser("ctl", help="operator commands to the running daemon")
    ctl_cli.add_arguments(ctl)

    check = sub.add_parser(
        "check-config",
        help="validate the configuration and every file and device it names, one line each",
    )
    _add_config(check)
    check.add_argument("--devices", help="device paths from `swabd sim-serve` (as `swabd run`)")
    check.add_argument(
        "--skip-devices",
        action="store_true",
        help="check the files only (an install before the devices are plugged in)",
    )

    add_locate(sub, _add_config)
    add_locator(sub, _add_config)

    add_tactile(sub, _add_config)  # record, render, export, import, evaluate

    log_commands.add_parser(sub, _add_config)  # swabd log info|plot|export|replay|recover
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "ctl":
            return ctl_cli.run(args)
        if args.command != "log":  # the log commands read the configuration inside the log
            args.config = install_paths.require_config(args.config)
        if args.command == "check-config":
            return check_config_cli(_load(args.config), args.devices, args.skip_devices)
        if args.command == "sim" and (args.sweep or args.plot):
            return _sweep(args)
        if args.command == "sim" and args.scenario == "compliance":
            return compliance_cli(_load(args.config), args.seed, args.json)
        if args.command == "sim":
            return sim_cli(
                _load(args.config),
                args.episodes,
                args.seed,
                args.jobs,
                args.json,
                args.log,
                args.faults,
            )
        if args.command == "run":
            config = _load(args.config)
            if args.control_socket:
                config = config.replace("control", socket_path=args.control_socket)
            if args.live_socket:
                config = config.replace("live", socket_path=args.live_socket)
            if args.log_dir:
                config = config.replace("daemon", log_dir=args.log_dir)
            return daemon_cli(config, args.devices)
        if args.command == "console":
            return _console(args)
        if args.command == "sim-serve":
            return sim_serve.run_cli(args)
        if args.command == "loopback":
            return loopback_cli(_load(args.config), args.seed, args.timeout, args.json, args.pumps)
        if args.command == "soak":
            return soak_cli(_load(args.config), args.minutes, args.seed, args.samplings, args.json)
        if args.command == "bench":
            return bench_cli(
                _load(args.config),
                args.what,
                args.cycles,
                args.seed,
                args.json,
                args.seconds,
                args.extractor or "",
                args.live,
            )
        if args.command == "calibrate":
            return calibrate_cli(_load(args.config), args)
        if args.command == "locate":
            return locate_cli(_load(args.config), args)
        if args.command == "locator":
            return locator_cli(_load(args.config), args)
        if args.command == "tactile":
            return tactile_cli(_load(args.config), args)
        if args.command == "log":
            return log_commands.run_cli(args)
    except SwabdError as exc:  # bad input or a failed device: its one line (it names itself)
        for line in str(exc).splitlines() or [""]:  # a StartupError: one line per failed device
            print(f"swabd: {line}", file=sys.stderr)
        return exit_status(exc)
    except KeyboardInterrupt:
        print(json.dumps({"interrupted": True}) if getattr(args, "json", False) else "")
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
