"""The MCAP log (docs/logging.md): writer, schemas and recovery of unfinished files."""

from swabd.log.recover import RecoveryReport, find_unfinished, is_complete, recover
from swabd.log.writer import (
    TOPIC_CYCLE,
    TOPIC_IMAGE,
    TOPIC_LOG,
    TOPIC_POSE,
    LogSettings,
    LogWriter,
    check_disk_budget,
    default_metadata,
    install_sigterm_finish,
)

__all__ = [
    "TOPIC_CYCLE",
    "TOPIC_IMAGE",
    "TOPIC_LOG",
    "TOPIC_POSE",
    "LogSettings",
    "LogWriter",
    "RecoveryReport",
    "check_disk_budget",
    "default_metadata",
    "find_unfinished",
    "install_sigterm_finish",
    "is_complete",
    "recover",
]
