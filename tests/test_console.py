"""`swabd console` without a browser (swabd/app/console.py): access, the command path to the
control socket, the history, the fault help, and live Foxglove through foxglove-sdk seen by a
WebSocket client speaking its protocol."""

from __future__ import annotations

import dataclasses
import json
import struct
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from websockets.sync.client import connect

from swabd.app import console as module
from swabd.app.console import Console, ConsoleConfig, ConsoleState, fault_help
from swabd.app.console_settings import hash_token, is_loopback, token_matches
from swabd.app.ctl import ControlServer
from swabd.app.registry import load_sections, loads_sections
from swabd.core.config import ConfigError
from swabd.core.faults import FAULT_TABLE, FaultCode
from swabd.log.live import LiveFeed
from swabd.log.schemas import INFO
from swabd.log.topics import TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE

from .conftest import ROOT

TOKEN = "correct horse battery staple"
SUBPROTOCOL: Any = "foxglove.sdk.v1"
WAIT_S = 20.0  # generous: the machine is shared


def _config(tmp_path: Path, **console: Any) -> ConsoleConfig:
    config = load_sections(ROOT / "config.toml", ConsoleConfig)
    config = config.replace("control", socket_path=str(tmp_path / "control.sock"))
    config = config.replace("live", socket_path=str(tmp_path / "live.sock"))
    return config.replace("console", port=0, **console)


class FakeDaemon:
    """A control socket that records what reaches it and answers ok."""

    def __init__(self, config: ConsoleConfig) -> None:
        self.requests: list[tuple[str, dict[str, Any]]] = []
        self.server = ControlServer(config.control, self._handle)

    def _handle(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        if cmd != "status":
            self.requests.append((cmd, args))
        return {"ok": True, "phase": "idle", "fault": "", "fault_code": ""}


@pytest.fixture
def running(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Console, FakeDaemon]]:
    changes = getattr(request, "param", {})
    config = _config(tmp_path, **changes)
    daemon = FakeDaemon(config)
    daemon.server.start()
    console = Console(config)
    thread = threading.Thread(target=console.serve_forever, daemon=True)
    thread.start()
    try:
        yield console, daemon
    finally:
        console.close()
        daemon.server.close()


def _post(url: str, body: dict[str, Any], token: str = "") -> tuple[int, dict[str, Any]]:
    headers = {"Content-Type": "application/json", **({"X-Swabd-Token": token} if token else {})}
    request = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=WAIT_S) as reply:
            return reply.status, json.loads(reply.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


SECURED = {"token_hash": hash_token(TOKEN, iterations=1000)}


@pytest.mark.parametrize("running", [SECURED], indirect=True)
def test_commands_without_the_token_never_reach_the_daemon(running) -> None:
    console, daemon = running
    for cmd in ("start", "abort", "reset"):
        status, reply = _post(console.url + f"api/{cmd}", {"confirm": True})
        assert status == 403 and not reply["ok"] and "no operator token" in reply["error"]
        status, reply = _post(console.url + f"api/{cmd}", {"confirm": True}, token="wrong")
        assert status == 403 and "valid operator token" in reply["error"]
    assert daemon.requests == []
    with urllib.request.urlopen(console.url + "api/state", timeout=WAIT_S) as reply:
        state = json.loads(reply.read())  # viewers read everything
    assert state["control"] == {"token_required": True, "authorised": False}


@pytest.mark.parametrize("running", [SECURED], indirect=True)
def test_with_the_token_commands_go_through_the_control_protocol(running) -> None:
    console, daemon = running
    assert _post(console.url + "api/start", {}, TOKEN) == (200, {"ok": True, **_IDLE})
    assert _post(console.url + "api/abort", {"reason": "button"}, TOKEN)[0] == 200
    status, reply = _post(console.url + "api/reset", {}, TOKEN)  # not confirmed: not sent
    assert status == 400 and "not confirmed" in reply["error"]
    assert _post(console.url + "api/reset", {"confirm": True}, TOKEN)[0] == 200
    assert [cmd for cmd, _ in daemon.requests] == ["start", "abort", "reset"]
    assert daemon.requests[1][1] == {"reason": "console: button"}


_IDLE = {"phase": "idle", "fault": "", "fault_code": ""}


def test_an_unreachable_daemon_is_a_reply_not_a_crash(tmp_path: Path) -> None:
    console = Console(_config(tmp_path))  # no control socket there
    try:
        status, reply = console.command("abort", None, {})
    finally:
        console.close()
    assert status == 502 and reply["error"].startswith("daemon unreachable")


def test_a_non_loopback_address_requires_a_token_hash() -> None:
    text = (ROOT / "config.toml").read_text()
    open_text = text.replace('listen_host = "127.0.0.1"', 'listen_host = "0.0.0.0"')
    with pytest.raises(ConfigError, match="not loopback: a token_hash is required"):
        loads_sections(open_text, "config.toml", ConsoleConfig)
    stored = hash_token(TOKEN, iterations=1000)
    secured = open_text.replace('token_hash = ""', f'token_hash = "{stored}"')
    assert loads_sections(secured, "config.toml", ConsoleConfig).console.listen_host == "0.0.0.0"
    bad = text.replace('token_hash = ""', 'token_hash = "sha1$x"')
    with pytest.raises(ConfigError, match="token_hash: must be 'pbkdf2_sha256"):
        loads_sections(bad, "config.toml", ConsoleConfig)


def test_the_token_hash_is_salted_and_checks_the_token() -> None:
    a, b = hash_token(TOKEN, iterations=1000), hash_token(TOKEN, iterations=1000)
    assert a != b and TOKEN not in a  # salted; the token itself is not stored
    assert token_matches(TOKEN, a) and token_matches(TOKEN, b)
    assert not token_matches(TOKEN + "x", a)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("192.168.1.5")


def _cycle(phase: str, time_s: float, force_n: float = 0.0, **fields: Any) -> dict[str, Any]:
    return {"phase": phase, "time_s": time_s, "force_n": force_n, "area": "", **fields}


def test_the_history_has_one_row_per_sampling_newest_first(tmp_path: Path) -> None:
    state = ConsoleState(_config(tmp_path).console)
    for message in (
        _cycle("idle", 0.0),
        _cycle("grip", 1.0),
        _cycle("sample", 3.0, 0.3, area="left"),
        _cycle("hold", 4.0, fault="arm feedback stale", latched_code="arm_stale"),
        _cycle("safe_retract", 5.0),  # the stop's retract resumes: the same sampling
        _cycle("hold", 6.0, fault="arm feedback stale", latched_code="arm_stale"),
        _cycle("prepare", 8.0),  # the reset's sensor preparation: not a sampling
        _cycle("idle", 9.0),
        _cycle("prepare", 9.5),
        _cycle("grip", 10.0),
        _cycle("sample", 12.0, 0.2, area="posterior"),
        _cycle("done", 20.0),
    ):
        state.on_cycle(message)
    first, second = state.snapshot(True, False)["history"][::-1]
    assert (first["end"], first["fault_code"], first["areas"]) == ("hold", "arm_stale", ["left"])
    assert first["peak_force_n"] == 0.3 and first["duration_s"] == 5.0
    assert (second["end"], second["fault"], second["areas"]) == ("done", "", ["posterior"])
    assert second["duration_s"] == 10.0


def test_the_latched_fault_comes_with_the_fault_tables_message() -> None:
    shown = fault_help("operator abort (button)", "operator")
    assert shown is not None
    assert shown["operator"] == FAULT_TABLE[FaultCode.OPERATOR].operator
    assert shown["reaction"] == "safe retract"
    assert fault_help("", "") is None


def _messages(ws: Any, deadline: float) -> Iterator[str | bytes]:
    while time.monotonic() < deadline:
        try:
            yield ws.recv(timeout=1.0)
        except TimeoutError:
            continue


def test_foxglove_advertises_the_logs_channels_and_sends_live_messages(tmp_path: Path) -> None:
    config = _config(tmp_path, foxglove=True, foxglove_port=0)
    feed = LiveFeed(config.live)
    feed.start()
    console = Console(config)
    assert console.foxglove is not None
    thread = threading.Thread(target=console.serve_forever, daemon=True)
    thread.start()
    url = f"ws://127.0.0.1:{console.foxglove.port}"
    deadline = time.monotonic() + WAIT_S * 2
    advertised: dict[str, dict[str, Any]] = {}
    payload = None
    try:
        # foxglove-sdk 0.30 speaks the protocol as "foxglove.sdk.v1" (the successor of
        # foxglove.websocket.v1, same messages); the older name alone is refused
        with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=WAIT_S) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            for frame in _messages(ws, deadline):
                feed.offer(time.time_ns(), 1, {"cycle": 1, "phase": "idle"}, None, None)
                feed.event(time.time_ns(), INFO, "idle")
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op.get("op") == "advertise":
                        advertised.update({c["topic"]: c for c in op["channels"]})
                    if TOPIC_CYCLE in advertised and op.get("op") == "advertise":
                        sub = {"id": 1, "channelId": advertised[TOPIC_CYCLE]["id"]}
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, data
                    subscription, _ = struct.unpack_from("<IQ", frame, 1)
                    assert subscription == 1
                    payload = json.loads(frame[13:])
                    break
    finally:
        console.close()
        feed.close()
    assert set(advertised) == {TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE}
    assert advertised[TOPIC_CYCLE]["schemaName"] == "swabd.Cycle"
    assert advertised[TOPIC_IMAGE]["schemaName"] == "foxglove.CompressedImage"
    assert advertised[TOPIC_CYCLE]["encoding"] == "json"
    assert json.loads(advertised[TOPIC_POSE]["schema"])["title"] == "foxglove.PoseInFrame"
    assert payload == {"cycle": 1, "phase": "idle"}


def test_the_page_is_served(tmp_path: Path) -> None:
    console = Console(dataclasses.replace(_config(tmp_path)))
    thread = threading.Thread(target=console.serve_forever, daemon=True)
    thread.start()
    try:
        with urllib.request.urlopen(console.url, timeout=WAIT_S) as reply:
            page = reply.read().decode()
    finally:
        console.close()
    assert 'id="btn-abort"' in page and 'id="phase"' in page


def test_a_token_is_hashed_once_right_or_wrong(monkeypatch: pytest.MonkeyPatch) -> None:
    checks: list[str] = []
    real = module.token_matches
    monkeypatch.setattr(module, "token_matches", lambda t, h: checks.append(t) or real(t, h))
    access = module.Access(hash_token(TOKEN, iterations=1000))
    assert [access.allows(TOKEN) for _ in range(3)] == [True] * 3
    assert [access.allows("wrong") for _ in range(3)] == [False] * 3
    assert not access.allows(None) and not access.allows("")
    assert checks == [TOKEN, "wrong"]
