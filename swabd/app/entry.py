"""The ``swabd`` program: ``swabd ctl`` goes straight to its own small command line
(:mod:`swabd.app.ctl_cli`), every other command to :mod:`swabd.app.cli`, which imports the
drivers, the simulator and the evaluation (about a second of CPU an operator's command need
not spend)."""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["ctl"]:
        from swabd.app.ctl_cli import main as ctl_main

        return ctl_main(args[1:])
    from swabd.app.cli import main as cli_main

    return cli_main(args)


if __name__ == "__main__":
    sys.exit(main())
