"""The robot's configuration: config.toml with the installed paths (systemd/install.sh step 4).

``python -m swabd.app.robot_config SRC DEST [--root DIR] [--set KEY=VALUE ...]`` writes DEST,
a copy of SRC (the repository's config.toml, every comment kept) in which the path keys of
:data:`swabd.app.install_paths.ROBOT_PATHS` name the unit's directories (/var/log/swabd,
/var/lib/swabd, /run/swabd; absolute, so nothing depends on the working directory or on where
the configuration file lies), each prefixed by ``--root`` (a staged install,
``make install-check``). ``--set`` rewrites further string keys the same way (the device paths
an integrator edits in step 5; the install check points them at ``swabd sim-serve``'s).

Only ``key = "string"`` lines are rewritten, inside their own ``[section]``; a key that is not
there exactly once is one line naming it (exit 2). DEST is then loaded like any configuration
and each rewritten key read back, so a file this writes always loads.

``python -m swabd.app.robot_config calibration-files CONFIG`` prints the calibration files
CONFIG names, one per line, absolute: where ``install.sh`` puts the repository's.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from swabd.app.install_paths import ROBOT_PATHS
from swabd.app.registry import load
from swabd.calibration.files import force_file, grip_file, reference_file
from swabd.core.config import ConfigError

_SECTION = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")


def rewrite(text: str, values: Mapping[str, str]) -> str:
    """``text`` with each dotted ``section.key`` of ``values`` set to its string value;
    ConfigError naming a key that is not a string assignment exactly once in its section."""
    lines = text.splitlines(keepends=True)
    section = ""
    found: dict[str, int] = dict.fromkeys(values, 0)
    patterns = {
        dotted: re.compile(rf'^(\s*{re.escape(dotted.rsplit(".", 1)[1])}\s*=\s*)"[^"]*"(.*)$')
        for dotted in values
    }
    for i, line in enumerate(lines):
        header = _SECTION.match(line)
        if header:
            section = header.group(1).strip()
            continue
        for dotted, value in values.items():
            if dotted.rsplit(".", 1)[0] != section:
                continue
            match = patterns[dotted].match(line.rstrip("\n"))
            if match:
                found[dotted] += 1
                end = "\n" if line.endswith("\n") else ""
                lines[i] = f"{match.group(1)}{json.dumps(value)}{match.group(2)}{end}"
    for dotted, count in found.items():
        if count != 1:
            raise ConfigError(
                f"{dotted}: found {count} times as a string assignment in its section "
                "(expected once)"
            )
    return "".join(lines)


def robot_values(root: str = "", extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The installed paths (prefixed by ``root``, a staged install) and ``extra`` keys."""
    prefix = root.rstrip("/")
    values = {key: prefix + path for key, path in ROBOT_PATHS.items()}
    values.update(extra or {})
    return values


def _assignments(items: Sequence[str]) -> dict[str, str]:
    values = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        values[key.strip()] = value
    return values


def write_robot_config(src: str | Path, dest: str | Path, values: Mapping[str, str]) -> None:
    """DEST from SRC with ``values``; loaded back and checked key by key before it replaces
    an older DEST (a reader never sees half a file)."""
    src, dest = Path(src), Path(dest)
    try:
        text = src.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read ({exc.strerror or exc})") from None
    head = (
        f"# The robot's configuration, written by `python -m swabd.app.robot_config` from {src}:\n"
        "# its path keys name the installed directories (systemd/README.md, 'Paths').\n"
    )
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
    tmp.write_text(head + rewrite(text, values), encoding="utf-8")
    try:
        config = load(tmp)
        for dotted, value in values.items():
            section, key = dotted.rsplit(".", 1)
            got: object = config
            for part in section.split("."):
                got = getattr(got, part)
            if getattr(got, key) != value:
                raise ConfigError(f"{dotted}: reads back as {getattr(got, key)!r}, not {value!r}")
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)


def calibration_files(config_path: str | Path) -> list[Path]:
    """The calibration files the configuration at ``config_path`` names (force, then the
    bare-film reference and the grip calibration where configured), where the daemon will
    look for them: what ``install.sh`` fills from the repository's calibration/."""
    config = load(config_path)
    named = (force_file(config), reference_file(config), grip_file(config))
    return [path for path in named if path is not None]


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    if args_in[:1] == ["calibration-files"]:  # install.sh: where to put the calibration
        if len(args_in) != 2:
            print(
                "usage: python -m swabd.app.robot_config calibration-files CONFIG", file=sys.stderr
            )
            return 2
        try:
            paths = calibration_files(args_in[1])
        except ConfigError as exc:
            print(f"swabd: {exc}", file=sys.stderr)
            return 2
        print("\n".join(str(path) for path in paths))
        return 0
    parser = argparse.ArgumentParser(prog="python -m swabd.app.robot_config", description=__doc__)
    parser.add_argument("src", help="the repository's config.toml")
    parser.add_argument("dest", help="the robot's configuration to write")
    parser.add_argument("--root", default="", help="prefix of a staged install (default: none)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = parser.parse_args(args_in)
    try:
        write_robot_config(args.src, args.dest, robot_values(args.root, _assignments(args.set)))
    except ConfigError as exc:
        print(f"swabd: {exc}", file=sys.stderr)
        return 2
    print(f"{args.dest}: written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
