"""A simulated camera source: rendered tactile frames written to a video file.

``write_tactile_video`` renders frames with the configured image model
(:func:`hal_sim.photometric.make_renderer`) along a blob track and writes them as Motion-JPEG
in an AVI container (``cv2.VideoWriter``, which the headless OpenCV wheel can write and
``drivers.camera.OpenCvCamera`` reads back through FFMPEG).
The file is a real camera source for the driver (pacing, looping, reconnect) and for
``swabd sim-serve``. It cannot react to the arm: the frames are fixed when the file is written.

``MjpegStreamServer`` is the live alternative: it serves frames from a callback (e.g. the
simulated world's renderer) as MJPEG over HTTP on the loopback interface
(``multipart/x-mixed-replace``, what IP cameras serve); the driver opens its ``url`` through
FFMPEG like any stream, so the simulated camera can follow a closed loop across processes.

The ground truth of every frame (``BlobTruth`` or None for a bare film) is returned, one entry
per frame, in frame order. JPEG loss moves a blob's measured centre by well under a pixel at
the FFMPEG writer's fixed MJPEG quality (it refuses ``VIDEOWRITER_PROP_QUALITY``; measured
here: centre within 0.05 px, radius within 0.1 px of the truth; ~0.5 MB per second of
60 fps 640x480 video; writing renders and encodes ~300 frames a second).
"""

from __future__ import annotations

import http.server
import math
import socketserver
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from .photometric import make_renderer
from .renderer import BlobTruth
from .settings import RendererSettings

BlobTrack = Callable[[float], BlobTruth | None] | Sequence[BlobTruth | None]


def circle_track(
    centre_px: tuple[float, float],
    path_radius_px: float = 40.0,
    blob_radius_px: float = 14.0,
    period_s: float = 2.0,
    bare_s: float = 0.5,
) -> Callable[[float], BlobTruth | None]:
    """A blob moving on a circle around ``centre_px``; no blob for the first ``bare_s``
    seconds (so a consumer can take the bare-film reference from the start of the file). The
    shape of a synthetic test video (driver tests, ``swabd bench loop``), not configuration:
    no device or patient is modelled by it."""
    cu, cv = centre_px

    def track(time_s: float) -> BlobTruth | None:
        if time_s < bare_s:
            return None
        phase = 2.0 * math.pi * (time_s - bare_s) / period_s
        return BlobTruth(
            cu + path_radius_px * math.cos(phase),
            cv + path_radius_px * math.sin(phase),
            blob_radius_px,
        )

    return track


def write_tactile_video(
    path: str | Path,
    settings: RendererSettings,
    seconds: float,
    fps: float,
    rng: np.random.Generator,
    blob_track: BlobTrack | None = None,
) -> list[BlobTruth | None]:
    """Write ``round(seconds * fps)`` rendered frames to ``path`` (.avi, MJPG); the truth per
    frame. ``blob_track``: a function of time (frame i is at i / fps) or one entry per frame;
    default a :func:`circle_track` around the sensing centre."""
    path = Path(path)
    count = max(1, round(seconds * fps))
    if blob_track is None:
        cu, cv = settings.sensing_centre_px
        blob_track = circle_track((cu, cv))
    if callable(blob_track):
        truth = [blob_track(i / fps) for i in range(count)]
    else:
        truth = list(blob_track)
        if len(truth) != count:
            raise ValueError(f"blob_track has {len(truth)} entries for {count} frames")
    renderer = make_renderer(settings, rng)
    size = (settings.image_width_px, settings.image_height_px)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), float(fps), size)
    if not writer.isOpened():
        raise OSError(f"{path}: cv2.VideoWriter cannot write MJPG/AVI here")
    try:
        for i, blob in enumerate(truth):
            writer.write(renderer.render(blob, i / fps))
    finally:
        writer.release()
    return truth


class MjpegStreamServer:
    """Serves ``frame_source()`` images (BGR uint8) as an MJPEG HTTP stream at ``fps``, to any
    number of clients, on ``host`` (loopback unless told: the simulator serves nothing beyond
    this machine; port 0 = any free port). A None from ``frame_source`` skips that tick.
    ``close()`` stops serving and drops the clients."""

    def __init__(
        self,
        frame_source: Callable[[], np.ndarray | None],
        fps: float,
        jpeg_quality: int,
        host: str = "127.0.0.1",
        port: int = 0,
    ) -> None:
        self._stop = threading.Event()
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                period, due = 1.0 / fps, time.monotonic()
                while not server._stop.is_set():
                    image = frame_source()
                    if image is not None:
                        _, jpeg = cv2.imencode(
                            ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
                        )
                        data = jpeg.tobytes()
                        head = f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(data)}"
                        try:
                            self.wfile.write(head.encode() + b"\r\n\r\n" + data + b"\r\n")
                        except OSError:
                            return  # the client went away
                    due = max(due + period, time.monotonic())
                    if server._stop.wait(max(0.0, due - time.monotonic())):
                        return

            def log_message(self, *args: object) -> None:
                pass

        self._httpd = socketserver.ThreadingTCPServer((host, port), Handler)
        self._httpd.daemon_threads = True
        self.url = f"http://{host}:{self._httpd.server_address[1]}/stream.mjpg"
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, name="mjpeg-server", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5.0)
