"""``python -m swabd``: the command line (swabd.app.cli)."""

from swabd.app.cli import main

raise SystemExit(main())
