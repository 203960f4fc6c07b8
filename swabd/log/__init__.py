"""The MCAP log (docs/logging.md).

Writing: ``topics`` (the topic names), ``schemas``, ``cycle_record`` (one cycle -> one flat
message), ``writer`` (the one writer thread behind a bounded queue), ``cycle_logger`` (what a
command running the cycle calls). Reading: ``reader`` (finished, unfinished and cut files),
``recover`` (unfinished files -> finished ones, the start-up scan), ``info``, ``plot``,
``export``, ``replay``. Their command line is :mod:`swabd.app.log_commands`.
"""
