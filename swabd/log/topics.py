"""The topics of a swabd MCAP log (docs/logging.md, "Topics"), defined once.

The writer, the cycle logger, replay, the reading commands, the bench and the tests all name a
topic through these constants, so a topic cannot be spelt two ways.
"""

from __future__ import annotations

from typing import Final

TOPIC_CYCLE: Final = "/swabd/cycle"  # swabd.Cycle, one flat record per cycle
TOPIC_IMAGE: Final = "/swabd/tactile_image"  # foxglove.CompressedImage at [log] image_rate_hz
TOPIC_LOG: Final = "/swabd/log"  # foxglove.Log: transitions, faults, back-offs, drops
TOPIC_POSE: Final = "/swabd/arm_pose"  # foxglove.PoseInFrame, every cycle
TOPIC_FRAME: Final = "/swabd/tactile_frame"  # every frame, lossless (PNG), with lossless_frames
#: swabd.Input: what the daemon did to the cycle between its steps (operator commands, the
#: start-up preparation and latch, SIGTERM, an error in its own work): replay applies them
TOPIC_INPUT: Final = "/swabd/input"
