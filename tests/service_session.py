"""A service session against ``swabd sim-serve`` (tests/test_log_replay_daemon.py): the daemon
comes up in HOLD on a latch the previous run left, the operator resets it, starts a sampling
and aborts it, resets, starts and aborts again, and SIGTERM ends the daemon. Its log holds
every kind of call the daemon makes on the cycle between its steps.

Behaviour only: each wait accepts HOLD too (a stall of this shared VM may latch a fault first;
the session and its log are then still a valid service log, only a different one).
"""

from __future__ import annotations

from pathlib import Path

from swabd.app.daemon import StateFile
from swabd.app.loopback import Operator, start_daemon, start_serve, stop_process
from swabd.app.registry import Config

#: the latch the "previous run" left (a fault with its code, as StateFile writes one)
LATCH_REASON = "arm feedback stale: age 40.0 ms > 30.0 ms"


def run_service_session(config: Config, work: Path, seed: int = 3) -> Path:
    """Run the session in ``work``; the daemon's log."""
    state = work / "daemon" / "swabd.state"  # the relative [daemon] state_file, in its cwd
    StateFile(state).write_now(
        {"state": "fault", "phase": "sample", "reason": LATCH_REASON, "code": "arm_stale"}
    )
    serve = start_serve(config, seed, work)
    daemon = None
    try:
        daemon = start_daemon(
            config, serve.paths_file, work / "control.sock", work / "logs", work / "daemon"
        )
        operator = Operator(daemon.socket)
        operator.wait_phase(("hold",), 30.0)
        for aborted_in, reason in (("insert", "patient coughed"), ("grip", "wrong swab")):
            for _attempt in range(3):  # a stall in the sensor's preparation holds it again
                operator.request("reset")
                if operator.wait_phase(("idle", "hold"), 30.0).get("phase") == "idle":
                    break
            operator.request("start")
            operator.wait_phase((aborted_in, "hold"), 60.0)
            operator.request("abort", reason=reason)
            operator.wait_phase(("hold",), 30.0)
        log = daemon.log_path()
    finally:
        if daemon is not None:
            stop_process(daemon.proc)
        stop_process(serve.proc)
    if not log:
        raise AssertionError("the daemon never said which log it opened")
    return Path(log)
