"""``python -m hal_sim serve --config PATH [--pumps emulator|firmware] [--seed N]``: the pump
link alone, on a pseudo-terminal whose path is printed (one line), until SIGTERM or SIGINT.

``python -m hal_sim limits --config PATH --out FILE.hex [--max-pressure-time-s S]``: the pump
board's EEPROM limits record for this configuration's limits ([sim.pumps] ceilings,
[sim.pump_mcu] trip levels and host timeout) as Intel HEX, for ``avrdude -U eeprom:w:FILE:i``
(docs/pump_firmware.md).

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

from .pump_firmware import FirmwareError, FirmwareLimits, FirmwarePumps, intel_hex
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
    limits = sub.add_parser("limits", help="write the board's EEPROM limits record (Intel HEX)")
    limits.add_argument("--config", required=True, help="config.toml")
    limits.add_argument("--out", required=True, help="the .hex file to write")
    limits.add_argument(
        "--max-pressure-time-s", type=int, default=600, help="longest hold of a setpoint, s"
    )
    args = parser.parse_args(argv)
    try:
        sim = load_sim(args.config).sim
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.command == "limits":
        record = FirmwareLimits(
            sim.pumps.gripper_ceiling_kpa,
            sim.pumps.sensor_vacuum_limit_kpa,
            sim.pump_mcu.overpressure_trip_kpa,
            sim.pump_mcu.vacuum_trip_kpa,
            round(sim.pump_mcu.host_timeout_s * 1e3),
            args.max_pressure_time_s,
        ).record()
        with open(args.out, "w", encoding="ascii") as f:
            f.write(intel_hex(record))
        print(f"{args.out}: {len(record)} bytes at EEPROM address 0")
        return 0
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
