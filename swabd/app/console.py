"""`swabd console`: the operator console, a small web server in its own process beside the daemon.

It never runs in the daemon's process and never touches a device. Three threads feed one
:class:`ConsoleState`: the status thread asks the daemon ``status`` over its control socket
every ``[console] status_interval_s`` (the same protocol and client as ``swabd ctl``); the live
thread reads the daemon's live feed (``[live] socket_path``, :mod:`swabd.log.live`): the newest
``swabd.Cycle`` message, the tactile image, the ``foxglove.Log`` events, from which it keeps
the history of the last samplings; with ``[console] foxglove`` it republishes every live
message to Foxglove (:mod:`swabd.app.foxglove_live`). The HTTP server (stdlib
``http.server``, one thread per request) serves the page (``console.html``), ``GET
/api/state`` (JSON), ``GET /api/image.jpg`` and ``POST /api/start|abort|reset``.

Commands go to the daemon as ``swabd ctl`` sends them, so every rule the daemon enforces still
holds (a start is refused in HOLD, a reset while a stop may still resume, ...); ``reset`` needs
``{"confirm": true}`` (the page asks first). Access: with ``[console] token_hash`` set, a
command needs the token in the ``X-Swabd-Token`` header (else 403 and nothing is sent to the
daemon); viewers without it see everything, read-only. A non-loopback ``listen_host`` requires
a token hash (the configuration refuses it otherwise). The control socket's permissions stay
the authority: the console can do only what its user may do with ``swabd ctl``.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import hashlib
import http.server
import json
import signal
import sys
import threading
import time
from dataclasses import dataclass
from importlib import resources
from typing import Any

from swabd.app.console_settings import ConsoleSettings, hash_token, token_matches
from swabd.app.ctl import ControlClient, ControlError, ControlSettings
from swabd.app.foxglove_live import FoxgloveLive
from swabd.core.config import Sections
from swabd.core.faults import FAULT_TABLE, code_of
from swabd.log.live import LiveClient, LiveSettings
from swabd.log.topics import TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG

RESTING = ("idle", "done", "hold")
_NOT_SAMPLING = (*RESTING, "prepare")  # no row of the history opens in these
_COMMANDS = ("start", "abort", "reset")
_TOKEN_HEADER = "X-Swabd-Token"
#: The longest request body the console reads, bytes (a command is ~30 bytes).
_MAX_BODY_BYTES = 1024
#: Wrong tokens remembered (their SHA-256), so a page left polling with one is cheap.
_BAD_TOKENS_KEPT = 64
_LEVELS = {0: "UNKNOWN", 1: "DEBUG", 2: "INFO", 3: "WARNING", 4: "ERROR", 5: "FATAL"}


@dataclass(frozen=True, eq=False)
class ConsoleConfig(Sections):
    """The sections ``swabd console`` reads."""

    control: ControlSettings
    live: LiveSettings
    console: ConsoleSettings


class ConsoleState:
    """What the page shows, written by the status and live threads, read by requests."""

    def __init__(self, settings: ConsoleSettings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self.status: dict[str, Any] = {}
        self.daemon_link = "not connected yet"
        self.live_link = "not connected yet"
        self.cycle: dict[str, Any] | None = None
        self.image = b""
        self.image_seq = 0
        self.events: collections.deque[dict[str, Any]] = collections.deque(
            maxlen=settings.events_kept
        )
        self.history: collections.deque[dict[str, Any]] = collections.deque(
            maxlen=settings.history_samplings
        )
        self._open: dict[str, Any] | None = None  # the sampling in progress
        self._phase = ""

    def set_status(self, status: dict[str, Any], link: str) -> None:
        with self._lock:
            self.status, self.daemon_link = status, link

    def set_live_link(self, link: str) -> None:
        with self._lock:
            self.live_link = link

    def on_cycle(self, message: dict[str, Any]) -> None:
        """The newest cycle. A sampling opens at the first phase after IDLE and PREPARE (the
        sensor's preparation also runs alone, after start-up and every reset) and closes at
        DONE or HOLD; a safe retract that resumes after HOLD reopens it (the live feed's 25 Hz
        sees every phase that lasts longer than 40 ms)."""
        with self._lock:
            self.cycle = message
            phase = str(message.get("phase", ""))
            if self._open is None and phase not in _NOT_SAMPLING:
                last = self.history[0] if self.history else None
                if phase == "safe_retract" and self._phase == "hold" and last is not None:
                    self._open, last["end"] = last, ""  # a stop's retract resumed
                elif self._phase in ("", "idle", "prepare"):
                    self._open = {
                        "started_utc": time.strftime("%H:%M:%S", time.gmtime()),
                        "areas": [],
                        "start_s": message.get("time_s"),
                        "duration_s": 0.0,
                        "peak_force_n": 0.0,
                        "end": "",
                        "fault": "",
                        "fault_code": "",
                    }
                    self.history.appendleft(self._open)
            sampling = self._open
            if sampling is not None:
                force_n, area = message.get("force_n"), message.get("area")
                if isinstance(force_n, (int, float)):
                    sampling["peak_force_n"] = max(sampling["peak_force_n"], float(force_n))
                if area and area not in sampling["areas"]:
                    sampling["areas"].append(area)
                start_s, now_s = sampling["start_s"], message.get("time_s")
                if isinstance(start_s, (int, float)) and isinstance(now_s, (int, float)):
                    sampling["duration_s"] = round(now_s - start_s, 2)
                if phase in ("done", "hold"):
                    sampling["end"] = phase
                    sampling["fault"] = message.get("fault", "")
                    sampling["fault_code"] = message.get("latched_code", "") or message.get(
                        "fault_code", ""
                    )
                    self._open = None
            self._phase = phase

    def on_image(self, jpeg: bytes) -> None:
        with self._lock:
            self.image = jpeg
            self.image_seq += 1

    def on_event(self, message: dict[str, Any]) -> None:
        stamp = message.get("timestamp") or {}
        when = time.strftime("%H:%M:%S", time.gmtime(int(stamp.get("sec", 0))))
        with self._lock:
            self.events.appendleft(
                {
                    "time": when,
                    "level": _LEVELS.get(int(message.get("level", 0)), "UNKNOWN"),
                    "message": str(message.get("message", "")),
                }
            )

    def snapshot(self, authorised: bool, token_required: bool) -> dict[str, Any]:
        with self._lock:
            status = dict(self.status)
            state: dict[str, Any] = {
                "status": status,
                "daemon_link": self.daemon_link,
                "live_link": self.live_link,
                "cycle": self.cycle,
                "image_seq": self.image_seq,
                "events": list(self.events),
                "history": [{**h, "areas": list(h["areas"])} for h in self.history],
            }
        state["fault"] = fault_help(status.get("fault", ""), status.get("fault_code", ""))
        state["control"] = {"token_required": token_required, "authorised": authorised}
        return state

    def jpeg(self) -> bytes:
        with self._lock:
            return self.image


def fault_help(reason: str, code: str) -> dict[str, str] | None:
    """The latched fault with the fault table's row: what the operator is told, the reaction."""
    if not reason:
        return None
    fault_code = code_of(code)
    rule = FAULT_TABLE.get(fault_code) if fault_code is not None else None
    return {
        "reason": reason,
        "code": code,
        "operator": rule.operator if rule else "see docs/safety.md (unknown code)",
        "reaction": rule.reaction if rule else "",
        "detection": rule.detection if rule else "",
    }


class Access:
    """The token check; verified tokens, and the last wrong ones, are remembered by their
    SHA-256 (PBKDF2 is slow on purpose) and only one PBKDF2 runs at a time (a guesser gets one
    core, never both)."""

    def __init__(self, token_hash: str) -> None:
        self.token_hash = token_hash
        self._good: set[bytes] = set()
        self._bad: collections.deque[bytes] = collections.deque(maxlen=_BAD_TOKENS_KEPT)
        self._lock = threading.Lock()

    @property
    def required(self) -> bool:
        return bool(self.token_hash)

    def allows(self, token: str | None) -> bool:
        if not self.token_hash:
            return True
        if not token:
            return False
        key = hashlib.sha256(token.encode()).digest()
        if key in self._good:
            return True
        if key in self._bad:  # a page polling with a wrong token costs no PBKDF2 each time
            return False
        with self._lock:
            ok = token_matches(token, self.token_hash)
        if ok:
            self._good.add(key)
        else:
            self._bad.append(key)
        return ok


class Console:
    """The console's threads and its HTTP server; :meth:`serve_forever` until :meth:`close`."""

    def __init__(self, config: ConsoleConfig) -> None:
        self.config = config
        s = config.console
        self.state = ConsoleState(s)
        self.access = Access(s.token_hash)
        self.client = ControlClient.from_settings(config.control)
        self._stop = threading.Event()
        self._serving = threading.Event()
        self.page = resources.files("swabd.app").joinpath("console.html").read_bytes()
        self.foxglove: FoxgloveLive | None = None
        if s.foxglove:
            self.foxglove = FoxgloveLive(s.foxglove_host, s.foxglove_port)
        self.httpd = http.server.ThreadingHTTPServer((s.listen_host, s.port), _handler(self))
        self.httpd.daemon_threads = True
        self._threads = [
            threading.Thread(target=self._poll_status, name="console-status", daemon=True),
            threading.Thread(target=self._read_live, name="console-live", daemon=True),
        ]

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host!s}:{port}/"

    def serve_forever(self) -> None:
        for thread in self._threads:
            thread.start()
        self._serving.set()
        self.httpd.serve_forever(poll_interval=0.2)

    def close(self) -> None:
        self._stop.set()
        if self._serving.is_set():  # shutdown() waits for serve_forever, which must have begun
            self.httpd.shutdown()
        self.httpd.server_close()
        if self.foxglove is not None:
            self.foxglove.stop()

    # -- the daemon's side --------------------------------------------------------------------
    def command(self, cmd: str, token: str | None, body: dict[str, Any]) -> tuple[int, dict]:
        """One operator command: (HTTP status, reply)."""
        if not self.access.allows(token):
            why = "a valid operator token is required" if token else "no operator token"
            return 403, {"ok": False, "error": f"{cmd} refused: {why} (read-only viewer)"}
        if cmd == "reset" and body.get("confirm") is not True:
            return 400, {"ok": False, "error": "reset refused: not confirmed"}
        args: dict[str, Any] = {"reason": f"console: {body.get('reason') or 'operator'}"[:200]}
        if cmd == "start" and isinstance(body.get("mode"), str):
            args["mode"] = body["mode"]
        try:
            return 200, self.client.request(cmd, **args)
        except ControlError as exc:
            return 502, {"ok": False, "error": f"daemon unreachable: {exc}"}

    def _poll_status(self) -> None:
        interval_s = self.config.console.status_interval_s
        while not self._stop.is_set():
            try:
                self.state.set_status(self.client.request("status"), "connected")
            except ControlError as exc:
                self.state.set_status({}, f"unreachable: {exc}")
            self._stop.wait(interval_s)

    def _read_live(self) -> None:
        path = self.config.live.socket_path
        if not path:
            self.state.set_live_link("off ([live] socket_path is empty)")
            return
        while not self._stop.is_set():
            client = LiveClient(path, timeout_s=max(5.0, 4 * self.config.console.reconnect_s))
            try:
                client.connect()
                self.state.set_live_link("connected")
                hello = json.loads(client.read_line())
                if self.foxglove is not None:
                    self.foxglove.advertise(hello.get("channels", {}))
                while not self._stop.is_set():
                    self._on_line(client.read_line())
            except (OSError, EOFError, ValueError) as exc:
                self.state.set_live_link(f"lost: {exc}")
            finally:
                client.close()
            self._stop.wait(self.config.console.reconnect_s)

    def _on_line(self, line: bytes) -> None:
        item = json.loads(line)
        topic, message = item["topic"], item["message"]
        if topic == TOPIC_CYCLE:
            self.state.on_cycle(message)
        elif topic == TOPIC_IMAGE:
            self.state.on_image(base64.b64decode(message["data"]))
        elif topic == TOPIC_LOG:
            self.state.on_event(message)
        if self.foxglove is not None:
            self.foxglove.publish(
                topic, int(item["log_time_ns"]), json.dumps(message, separators=(",", ":")).encode()
            )


def _handler(console: Console) -> type[http.server.BaseHTTPRequestHandler]:
    class Handler(http.server.BaseHTTPRequestHandler):
        server_version = "swabd-console"

        def log_message(self, format: str, *args: Any) -> None:  # quiet: one line per poll
            pass

        def _send(self, code: int, body: bytes, kind: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            # the browser may give up on a reply (a newer image was asked for): not an error
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                self.wfile.write(body)

        def _json(self, code: int, value: Any) -> None:
            self._send(code, json.dumps(value).encode(), "application/json")

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._send(200, console.page, "text/html; charset=utf-8")
            elif path == "/api/state":
                token = self.headers.get(_TOKEN_HEADER)
                authorised = console.access.allows(token) if token else not console.access.required
                self._json(200, console.state.snapshot(authorised, console.access.required))
            elif path == "/api/image.jpg":
                jpeg = console.state.jpeg()
                if jpeg:
                    self._send(200, jpeg, "image/jpeg")
                else:
                    self._json(404, {"ok": False, "error": "no tactile image yet"})
            else:
                self._json(404, {"ok": False, "error": f"no such page {path[:80]!r}"})

        def do_POST(self) -> None:
            path = self.path.split("?", 1)[0]
            cmd = path.removeprefix("/api/")
            if not path.startswith("/api/") or cmd not in _COMMANDS:
                self._json(404, {"ok": False, "error": f"no such command {path[:80]!r}"})
                return
            try:
                length = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                length = -1
            if not 0 <= length <= _MAX_BODY_BYTES:
                self._json(400, {"ok": False, "error": "bad Content-Length"})
                return
            try:
                body = json.loads(self.rfile.read(length) or b"{}")
            except ValueError:
                body = None
            if not isinstance(body, dict):
                self._json(400, {"ok": False, "error": "the body must be a JSON object"})
                return
            code, reply = console.command(cmd, self.headers.get(_TOKEN_HEADER), body)
            self._json(code, reply)

    return Handler


def run_cli(config: ConsoleConfig, hash_stdin: bool) -> int:
    """``swabd console``: serve until SIGTERM/SIGINT; ``--hash-token``: print the hash of the
    token read from stdin (for ``[console] token_hash``)."""
    if hash_stdin:
        token = sys.stdin.readline().strip()
        if len(token) < 8:
            print("swabd console: the token must have at least 8 characters", file=sys.stderr)
            return 2
        print(hash_token(token))
        return 0
    try:
        console = Console(config)
    except OSError as exc:
        s = config.console
        print(f"swabd console: cannot listen on {s.listen_host}:{s.port}: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _interrupt)
    print(f"console on {console.url}", flush=True)
    if console.foxglove is not None:
        print(f"foxglove on ws://{console.foxglove.host}:{console.foxglove.port}", flush=True)
    try:
        console.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        console.close()
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
