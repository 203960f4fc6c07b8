"""[console]: the operator console's section (``swabd console``, :mod:`swabd.app.console`), apart
from it so the section registry can name it without an import circle; and the token hash."""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import secrets

from swabd.core.config import ConfigError, param, settings_class

#: PBKDF2-SHA256 iterations of a new token hash (OWASP's 2023 figure for PBKDF2-HMAC-SHA256);
#: the hash string carries its own count, so older hashes stay valid.
TOKEN_ITERATIONS = 600_000
_SCHEME = "pbkdf2_sha256"


def hash_token(token: str, iterations: int = TOKEN_ITERATIONS) -> str:
    """``pbkdf2_sha256$ITERATIONS$SALT_HEX$HASH_HEX`` of ``token`` (a fresh random salt)."""
    salt = secrets.token_bytes(16)
    digest = hashlib.pbkdf2_hmac("sha256", token.encode(), salt, iterations)
    return f"{_SCHEME}${iterations}${salt.hex()}${digest.hex()}"


def _parts(stored: str) -> tuple[int, bytes, bytes]:
    """The hash string's iterations, salt and digest; ValueError naming what is wrong."""
    fields = stored.split("$")
    if len(fields) != 4 or fields[0] != _SCHEME:
        raise ValueError(
            f"must be '{_SCHEME}$ITERATIONS$SALT_HEX$HASH_HEX' (swabd console --hash-token)"
        )
    iterations = int(fields[1])
    if iterations < 1:
        raise ValueError("iterations must be >= 1")
    salt, digest = bytes.fromhex(fields[2]), bytes.fromhex(fields[3])
    if len(salt) < 8 or len(digest) != 32:
        raise ValueError("needs a salt of >= 8 bytes and a 32-byte SHA-256 digest")
    return iterations, salt, digest


def token_matches(token: str, stored: str) -> bool:
    """Whether ``token`` hashes to ``stored`` (constant-time comparison)."""
    iterations, salt, digest = _parts(stored)
    return hmac.compare_digest(
        hashlib.pbkdf2_hmac("sha256", token.encode(), salt, iterations), digest
    )


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a literal address or 'localhost') is a loopback address."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@settings_class
class ConsoleSettings:
    """[console]: the operator console and its live Foxglove server."""

    listen_host: str = param("address the console's HTTP server binds")
    port: int = param("its TCP port, 0 = any free port (printed at start)", min=0, max=65535)
    token_hash: str = param("PBKDF2 hash of the operator token, '' = none (loopback only)")
    status_interval_s: float = param("how often the console asks the daemon", min=0.05, max=5.0)
    reconnect_s: float = param("retry interval of the control and live links", min=0.1, max=30.0)
    history_samplings: int = param("samplings the history keeps", min=1, max=1000)
    events_kept: int = param("log events the page shows", min=1, max=1000)
    foxglove: bool = param("serve the live channels to Foxglove (foxglove-sdk)")
    foxglove_host: str = param("address of the Foxglove WebSocket server")
    foxglove_port: int = param("its TCP port, 0 = any free port", min=0, max=65535)

    def validate(self) -> None:
        if not self.listen_host:
            raise ConfigError("listen_host = '': must name an address (127.0.0.1: this host)")
        if self.token_hash:
            try:
                _parts(self.token_hash)
            except ValueError as exc:
                raise ConfigError(f"token_hash: {exc}") from None
        elif not is_loopback(self.listen_host):
            raise ConfigError(
                f"listen_host = {self.listen_host!r} is not loopback: a token_hash is required "
                "(swabd console --hash-token)"
            )
