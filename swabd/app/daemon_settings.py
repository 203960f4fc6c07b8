"""[daemon]: the daemon's own section, apart from :mod:`swabd.app.daemon` so the section
registry (:mod:`swabd.app.registry`, which the daemon imports for its ``Config``) can name it
without an import circle."""

from __future__ import annotations

from swabd.core.config import ConfigError, param, settings_class


@settings_class
class DaemonSettings:
    """[daemon]"""

    log_dir: str = param("directory of the MCAP logs (recovered at start-up)")
    locator_url: str = param("mouth detection endpoint (empty: none configured)")
    locator_socket: str = param("Unix socket of `swabd locator` (empty: none configured)")
    startup_timeout_s: float = param("each device must deliver data within this", min=0.1)
    stop_timeout_s: float = param("SIGTERM: longest safe retract before giving up", min=0.1)
    state_file: str = param(
        "persistent latch: sampling in progress / latched fault (relative: working directory)"
    )

    def validate(self) -> None:
        if self.locator_url and self.locator_socket:
            raise ConfigError(
                "locator_url and locator_socket are both set: LOCATE reads one mouth "
                "detection (empty the other)"
            )
