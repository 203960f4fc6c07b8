"""protocols/slcan.py: the chunked slcan reader splits a burst into python-can messages."""

from __future__ import annotations

from protocols.slcan import ChunkedSlcanBus


def test_a_burst_of_frames_read_in_one_chunk_becomes_each_message() -> None:
    bus = ChunkedSlcanBus(channel="loop://", bitrate=1_000_000, timeout=0.01)
    try:
        # the loop:// port echoes what the bus wrote at open (close, bit rate, open commands)
        echoed = []
        while (message := bus._read(0.05)) is not None:
            echoed.append(message)
        assert "S8\r" in echoed and echoed[-1] == "O\r"
        burst = b"t2A28" + b"0102030405060708" + b"\r" + b"t2A32" + b"0A0B" + b"\r" + b"t1"
        bus.serialPortOrig.write(burst)
        first = bus.recv(0.1)
        second = bus.recv(0.1)
        assert first.arbitration_id == 0x2A2 and bytes(first.data) == bytes(range(1, 9))
        assert second.arbitration_id == 0x2A3 and bytes(second.data) == b"\x0a\x0b"
        assert bus.recv(0.02) is None  # the partial frame waits for its terminator
        bus.serialPortOrig.write(b"231FF\r\x07")
        third = bus.recv(0.1)
        assert third.arbitration_id == 0x123 and bytes(third.data) == b"\xff"
        assert bus._read(0.1) == "\x07"  # an ERROR reply is its own message
    finally:
        bus.shutdown()
