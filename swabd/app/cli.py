"""The `swabd` command.

Every subcommand takes ``--config PATH`` (default ``./config.toml``). Bad input never ends in
a traceback: configuration and data errors print one line naming what is wrong and exit 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence

from swabd.core.config import ConfigError, load


def _add_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="config.toml", help="configuration file (TOML)")


def _parser() -> argparse.ArgumentParser:
    from swabd.app.ctl import START_MODES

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
        "--scenario",
        choices=("sampling", "compliance"),
        default="sampling",
        help="sampling (default) or compliance: scripted touches in six directions",
    )

    from swabd.app.calibrate import add_parser as add_calibrate  # reference, force, grip

    add_calibrate(sub, _add_config)

    run = sub.add_parser("run", help="the daemon: real drivers, the 125 Hz loop, the operator")
    _add_config(run)
    run.add_argument("--devices", help="device paths from `hal_sim serve` (JSON file)")
    run.add_argument("--control-socket", help="override [control] socket_path")
    run.add_argument("--log-dir", help="override [daemon] log_dir")

    loop = sub.add_parser("loopback", help="one real-time sampling: hal_sim serve + swabd run")
    _add_config(loop)
    loop.add_argument("--seed", type=int, default=1, help="patient seed (default 1)")
    loop.add_argument("--timeout", type=float, default=60.0, help="longest sampling, s")
    loop.add_argument("--json", action="store_true", help="print the result as JSON")

    soak = sub.add_parser("soak", help="loopback sampling after sampling for M minutes")
    _add_config(soak)
    soak.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    soak.add_argument("--seed", type=int, default=1, help="patient seed (default 1)")
    soak.add_argument("--samplings", type=int, default=0, help="stop after N (0: no limit)")
    soak.add_argument("--json", action="store_true", help="only the JSON line")

    bench = sub.add_parser("bench", help="benchmarks that print numbers")
    _add_config(bench)
    bench.add_argument(
        "what", choices=("cycle", "loop"), help="cycle: compute time; loop: period error"
    )
    bench.add_argument("--seconds", type=float, default=10.0, help="loop: seconds per run")
    bench.add_argument("--cycles", type=int, default=5000, help="at least this many cycles")
    bench.add_argument("--seed", type=int, default=1, help="base seed (default 1)")
    bench.add_argument("--json", action="store_true", help="only the JSON line")
    bench.add_argument(
        "--extractor",
        choices=("classical", "fcn"),
        help="contact extractor (default: [tactile] extractor)",
    )

    ctl = sub.add_parser("ctl", help="operator commands to the running daemon")
    _add_config(ctl)
    ctl.add_argument("cmd", choices=("status", "start", "abort", "reset"), help="the command")
    ctl.add_argument("--reason", help="one line recorded with the command")
    ctl.add_argument(
        "--mode",
        choices=START_MODES,
        help="start: sampling (default) or compliance (a hand guides the swab; no patient)",
    )
    ctl.add_argument("--json", action="store_true", help="print the reply as JSON")
    ctl.add_argument("--socket", help="override [control] socket_path")

    check = sub.add_parser("check-config", help="validate the configuration and exit")
    _add_config(check)

    from swabd.app.locate import add_parser as add_locate  # swabd locate

    add_locate(sub, _add_config)

    log = sub.add_parser("log", help="read MCAP logs: info, plot, export, replay, recover")
    log_sub = log.add_subparsers(
        dest="log_command", required=True, metavar="{info,plot,export,replay,recover}"
    )
    from swabd.log.tools import add_parsers as add_log_tools  # info, plot, export

    add_log_tools(log_sub, _add_config)
    from swabd.log import recover, replay

    for module in (replay, recover):
        _add_config(module.add_parser(log_sub))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "check-config":
            load(args.config)
            print(f"{args.config}: ok")
            return 0
        if args.command == "ctl":
            from swabd.app.ctl import run_cli as ctl_cli

            settings = load(args.config, sections=("control",)).control
            if args.socket:
                settings = dataclasses.replace(settings, socket_path=args.socket)
            if args.mode is not None and args.cmd != "start":
                print("swabd: ctl: --mode is only for start", file=sys.stderr)
                return 2
            return ctl_cli(settings, args.cmd, args.reason, args.json, args.mode)
        if args.command == "sim" and args.scenario == "compliance":
            from swabd.evaluation.compliance import run_cli as compliance_cli

            return compliance_cli(load(args.config), args.seed, args.json)
        if args.command == "sim":
            from swabd.evaluation.simulate import run_cli

            return run_cli(
                load(args.config),
                args.episodes,
                args.seed,
                args.jobs,
                args.json,
                args.log,
                args.faults,
            )
        if args.command == "run":
            from swabd.app.daemon import run_cli as daemon_cli

            config = load(args.config)
            if args.control_socket:
                config = config.replace("control", socket_path=args.control_socket)
            if args.log_dir:
                config = config.replace("daemon", log_dir=args.log_dir)
            return daemon_cli(config, args.devices)
        if args.command == "loopback":
            from swabd.app.loopback import run_cli as loopback_cli

            return loopback_cli(load(args.config), args.seed, args.timeout, args.json)
        if args.command == "soak":
            from swabd.app.soak import run_cli as soak_cli

            return soak_cli(load(args.config), args.minutes, args.seed, args.samplings, args.json)
        if args.command == "bench":
            from swabd.app.bench import run_cli as bench_cli

            return bench_cli(
                load(args.config),
                args.what,
                args.cycles,
                args.seed,
                args.json,
                args.seconds,
                args.extractor or "",
            )
        if args.command == "calibrate":
            from swabd.app.calibrate import run_cli as calibrate_cli

            return calibrate_cli(args)
        if args.command == "locate":
            from swabd.app.locate import run_cli as locate_cli

            return locate_cli(load(args.config), args)
        if args.command == "log" and args.log_command in ("info", "plot", "export"):
            from swabd.log.tools import run_cli as log_tools_cli

            return log_tools_cli(args)
        if args.command == "log":
            from swabd.log import recover, replay

            tool = {"replay": replay, "recover": recover}[args.log_command]
            return tool.run_cli(args)
    except ConfigError as exc:
        print(f"swabd: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # data files (calibration, reference) name themselves
        print(f"swabd: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(json.dumps({"interrupted": True}) if getattr(args, "json", False) else "")
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
