"""Builds what the firmware tests need (``make firmware``: the toolchain is installed with
apt-get when missing). A test skips only when the toolchain cannot be installed here (no apt-get,
not root and no sudo); a build error fails it."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "firmware" / "build"


def _can_install() -> bool:
    return shutil.which("apt-get") is not None and (
        os.geteuid() == 0 or shutil.which("sudo") is not None
    )


@functools.cache
def _make(target: str) -> str:
    """'' when ``make target`` succeeded, else its output's tail."""
    run = subprocess.run(
        ["make", "--no-print-directory", "-C", str(ROOT), target],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    return "" if run.returncode == 0 else (run.stdout + run.stderr)[-3000:]


def native_core() -> Path:
    """firmware/build/libpumpcore.so (needs only the host's C compiler)."""
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler on this machine")
    error = _make_in_firmware("native")
    assert not error, error
    return BUILD / "libpumpcore.so"


@functools.cache
def _make_in_firmware(target: str) -> str:
    run = subprocess.run(
        ["make", "--no-print-directory", "-C", str(ROOT / "firmware"), target],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    return "" if run.returncode == 0 else (run.stdout + run.stderr)[-3000:]


def firmware() -> Path:
    """The built firmware/build directory: pump.elf, pump_test.elf, the pumpsim harness."""
    error = _make("firmware")
    if error and shutil.which("avr-gcc") is None and not _can_install():
        pytest.skip("the AVR toolchain is missing and cannot be installed here (no apt-get/root)")
    assert not error, error
    return BUILD
