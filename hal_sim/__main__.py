"""``python -m hal_sim serve --config PATH [--pumps emulator|firmware] [--seed N]``: the pump
link alone, on a pseudo-terminal whose path is printed (one line), until SIGTERM or SIGINT.

``--pumps emulator`` (default): the Python emulator (:mod:`hal_sim.pump_mcu`); ``--pumps
firmware``: the real firmware in simavr (:mod:`hal_sim.pump_firmware`, needs ``make
firmware``). The whole simulated device (world, arm, camera) is ``swabd sim-serve``, which
takes the same ``--pumps``: it needs the daemon's mouth detection, which hal_sim does not
import.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from swabd.core.config import ConfigError

from .pump_firmware import FirmwareError, FirmwarePumps
from .pump_mcu import PumpMcu, open_pty_pair
from .settings import load_sim

BACKENDS = ("emulator", "firmware")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hal_sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    serve = sub.add_parser("serve", help="serve the pump link on a pseudo-terminal")
    serve.add_argument("--config", required=True, help="config.toml")
    serve.add_argument("--pumps", choices=BACKENDS, default="emulator", help="pump backend")
    serve.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    args = parser.parse_args(argv)
    try:
        sim = load_sim(args.config).sim
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    board: PumpMcu | FirmwarePumps
    if args.pumps == "firmware":
        try:
            board = FirmwarePumps(sim.pumps, sim.pump_mcu, sim.pump_firmware, seed=args.seed)
        except FirmwareError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        path = board.path
    else:
        path, fd = open_pty_pair()
        board = PumpMcu(sim.pumps, sim.pump_mcu, fd, seed=args.seed).start()
    try:
        print(path, flush=True)
        while not done.wait(0.5):
            pass
    finally:
        board.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
