"""The MCAP log (docs/logging.md).

``writer`` (the one writer thread behind a bounded queue), ``schemas``, ``cycle_record`` (one
cycle -> one flat message), ``cycle_logger`` (what a command running the cycle calls),
``recover`` (unfinished files), ``tools`` (info, plot, export), ``replay``.
"""
