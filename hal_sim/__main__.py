"""``python -m hal_sim serve --config PATH [--seed S] [--paths-file FILE]
[--real-time-factor F]``: see :mod:`hal_sim.serve`."""

from __future__ import annotations

import sys

USAGE = "usage: python -m hal_sim serve --config PATH [--seed S] [--paths-file FILE]"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if args else 2
    if args[0] != "serve":
        print(f"error: unknown command {args[0]!r}\n{USAGE}", file=sys.stderr)
        return 2
    from .serve import serve_main

    return serve_main(args[1:])


if __name__ == "__main__":
    sys.exit(main())
