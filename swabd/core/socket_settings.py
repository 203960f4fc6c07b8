"""Checks of a Unix socket's settings shared by every socket the daemon serves (control, live).

One rule for all: the path fits ``sun_path`` and the file mode lets the owner read and write
and others nothing (the group is the operators').
"""

from __future__ import annotations

import os

from swabd.core.errors import ConfigError

#: the longest socket path, bytes: ``sun_path`` is 108 bytes with its terminating NUL
MAX_SOCKET_PATH_BYTES = 107


def check_socket_path(path: str) -> None:
    """``path`` fits ``sun_path`` (else a one-line :class:`ConfigError`)."""
    if len(os.fsencode(path)) > MAX_SOCKET_PATH_BYTES:
        raise ConfigError(f"socket_path = {path!r}: longer than {MAX_SOCKET_PATH_BYTES} bytes")


def socket_file_mode(text: str) -> int:
    """``socket_mode`` (octal text such as ``"0660"``) as an integer: owner read and write
    required, nothing for others (else a one-line :class:`ConfigError`)."""
    if not (3 <= len(text) <= 4 and all(c in "01234567" for c in text)):
        raise ConfigError(f"socket_mode = {text!r}: must be an octal mode such as '0660'")
    mode = int(text, 8)
    if mode > 0o777 or (mode & 0o007) or (mode & 0o600) != 0o600:
        raise ConfigError(
            f"socket_mode = {text!r}: owner needs read+write, others nothing (e.g. '0660')"
        )
    return mode
