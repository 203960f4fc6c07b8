"""A console viewer and a Foxglove client in one process, for ``swabd bench loop --live``.

``python -m swabd.app.console_probe CONSOLE_URL FOXGLOVE_URL``: polls ``/api/state`` at the
page's 4 Hz and fetches each new tactile image, as the page does, and subscribes to every
channel of the Foxglove server, until SIGTERM; prints ``connected`` once both are up, then (at
SIGTERM) one JSON line of counts. The bench's own process stays free of this work: it measures
the loop.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import urllib.request
from typing import Any

#: the page's poll interval, s (console.html's POLL_MS)
PAGE_POLL_S = 0.25
SUBPROTOCOL: Any = "foxglove.sdk.v1"  # foxglove-sdk 0.30's name of the WebSocket protocol


def _foxglove(url: str, stop: threading.Event, counts: dict[str, int], up: threading.Event) -> None:
    from websockets.sync.client import connect  # the bench's optional client (test extra)

    with connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        up.set()
        next_id = 1
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    subs = []
                    for channel in op["channels"]:
                        subs.append({"id": next_id, "channelId": channel["id"]})
                        next_id += 1
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                counts["foxglove_messages"] += 1
                counts["foxglove_bytes"] += len(frame)


def main(argv: list[str]) -> int:
    console_url, foxglove_url = argv[0], argv[1]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    counts = {"states": 0, "images": 0, "foxglove_messages": 0, "foxglove_bytes": 0}
    up = threading.Event()
    thread = threading.Thread(target=_foxglove, args=(foxglove_url, stop, counts, up))
    thread.start()
    up.wait(30.0)
    print("connected", flush=True)
    seq = -1
    while not stop.is_set():
        with urllib.request.urlopen(console_url + "api/state", timeout=10.0) as reply:
            state = json.loads(reply.read())
        counts["states"] += 1
        if state["image_seq"] != seq and state["image_seq"] > 0:
            seq = state["image_seq"]
            with urllib.request.urlopen(console_url + "api/image.jpg", timeout=10.0) as reply:
                reply.read()
            counts["images"] += 1
        stop.wait(PAGE_POLL_S)
    thread.join()
    print(json.dumps(counts), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
