"""``python -m swabd``: the command line (swabd.app.entry: ``ctl`` first, then swabd.app.cli)."""

from swabd.app.entry import main

raise SystemExit(main())
