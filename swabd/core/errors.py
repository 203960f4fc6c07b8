"""The error hierarchy: what a command can fail on that is not a bug in swabd.

::

    SwabdError
    ├── ConfigError  the configuration: a key missing, unknown, of the wrong type, out of range
    ├── DataError    an input file or stream: a calibration, a reference frame, force samples,
    │                an image, a depth map, landmarks, a model, a trace, a command-line value
    ├── DeviceError  a device could not be opened, or did not reach the state a procedure needs
    │   └── StartupError  `swabd run`: the devices that failed at start, one line each
    └── LogError     an MCAP log that is not one, is truncated or corrupt, or lacks what is asked

Every one carries **one line** (a :class:`StartupError` one per failed device) that names
what is wrong (the file, the key, the value, what is allowed). ``swabd/app/cli.py`` prints
each line as ``swabd: LINE`` and exits with the status of :data:`EXIT_STATUS`; any other
exception is a bug and surfaces as one, with its traceback.

ConfigError, DataError and LogError are also ``ValueError`` (they were plain ``ValueError``
before the hierarchy; callers that catch ``ValueError`` around bad input keep working).
A ``ValueError`` that is *not* a SwabdError is a programming error: a caller passing a
non-finite setpoint, a bad argument to a helper.
"""

from __future__ import annotations


class SwabdError(Exception):
    """Bad input or a failed device: one line for the person who ran the command."""


class ConfigError(SwabdError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


class DataError(SwabdError, ValueError):
    """An input file or stream (calibration, reference, samples, image, model, trace) or a
    command-line value is unreadable, malformed or implausible."""


class DeviceError(SwabdError):
    """A device could not be opened or used, or did not settle where a procedure needs it."""


class StartupError(DeviceError):
    """`swabd run`: every device that could not be opened or did not deliver at start, one
    line each, naming where it is configured (``pumps.port = '/dev/ttyACM0': cannot open: No
    such file or directory``). Exit 2: like a configuration, it is the installation the
    operator must fix (a path, a port, a cable) before the daemon can run at all."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__("\n".join(lines))
        self.lines = lines


class LogError(SwabdError, ValueError):
    """An MCAP log that is not one, is truncated or corrupt, or lacks what was asked of it."""


#: The exit status of each error (the first matching class, in order): 2 for input the user
#: must fix (a file, a key, a command-line value, a device path missing at start), 1 for a
#: device or procedure that failed.
EXIT_STATUS: tuple[tuple[type[SwabdError], int], ...] = (
    (ConfigError, 2),
    (StartupError, 2),
    (DataError, 2),
    (LogError, 2),
    (DeviceError, 1),
    (SwabdError, 1),
)


def exit_status(error: SwabdError) -> int:
    """The exit status for ``error`` (:data:`EXIT_STATUS`)."""
    return next(status for kind, status in EXIT_STATUS if isinstance(error, kind))
