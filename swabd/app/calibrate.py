"""`swabd calibrate reference|force|grip`: the subcommands' arguments and their dispatch."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from swabd.calibration.common import Progress, config_relative
from swabd.calibration.force_fit import run as run_force
from swabd.calibration.grip import run as run_grip
from swabd.calibration.reference import CaptureError
from swabd.calibration.reference import run as run_reference
from swabd.core.config import Config


def add_parser(sub, add_config: Callable[[argparse.ArgumentParser], None]) -> None:
    cal = sub.add_parser("calibrate", help="calibration tools: reference, force, grip")
    tools = cal.add_subparsers(
        dest="calibrate_command", required=True, metavar="{reference,force,grip}"
    )

    ref = tools.add_parser("reference", help="capture the bare-film reference once settled")
    add_config(ref)
    where = ref.add_mutually_exclusive_group()
    where.add_argument("--sim", action="store_true", help="the simulated pumps and camera")
    where.add_argument("--devices", help="device paths from `hal_sim serve` (JSON file)")
    ref.add_argument("--seed", type=int, default=1, help="--sim: bench seed (default 1)")
    ref.add_argument("--out", help="output .npz (default: [calibration] reference_file)")
    ref.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    force = tools.add_parser("force", help="fit the offset -> force model (docs/calibration.md)")
    add_config(force)
    what = force.add_mutually_exclusive_group(required=True)
    what.add_argument("--samples", metavar="CSV", help="fit these gauge readings")
    what.add_argument("--collect-sim", metavar="CSV", help="write 160 simulated rig readings")
    what.add_argument("--sim", action="store_true", help="collect on the simulated rig and fit")
    force.add_argument("--holdout", metavar="CSV", help="judge the fit on these (else k-fold)")
    force.add_argument("--seed", type=int, default=7, help="simulated rig seed (default 7)")
    force.add_argument("--out", help="output JSON (default: [force] calibration_file)")
    force.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    grip = tools.add_parser("grip", help="centre the swab in the gripper from the tactile image")
    add_config(grip)
    grip.add_argument("--sim", action="store_true", help="the simulated grip rig")
    grip.add_argument("--seed", type=int, default=1, help="--sim: rig seed (default 1)")
    grip.add_argument("--out", help="output JSON (default: [calibration] grip_file)")
    grip.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _out(config: Config, given: str | None, configured: str, key: str) -> Path:
    if given:
        return Path(given)
    if not configured:
        raise ValueError(f"{key} is empty: give --out")
    return config_relative(config, configured)


def run_cli(config: Config, args: argparse.Namespace) -> int:
    command = args.calibrate_command
    progress = Progress(f"calibrate {command}", args.quiet)
    if command == "force":
        if args.holdout and not args.samples:
            raise ValueError("--holdout needs --samples (--sim judges on its own readings)")
        return run_force(
            config,
            samples=args.samples,
            holdout=args.holdout,
            collect_sim=args.collect_sim,
            sim=args.sim,
            seed=args.seed,
            out=args.out,
            progress=progress,
        )
    if command == "reference":
        out = _out(
            config, args.out, config.calibration.reference_file, "[calibration] reference_file"
        )
        try:
            return run_reference(
                config,
                sim=args.sim,
                seed=args.seed,
                devices_file=args.devices,
                out=out,
                progress=progress,
            )
        except CaptureError as exc:
            print(f"swabd: calibrate reference: {exc}; nothing written", file=sys.stderr)
            return 1
    out = _out(config, args.out, config.calibration.grip_file, "[calibration] grip_file")
    return run_grip(config, sim=args.sim, seed=args.seed, out=out, progress=progress)
