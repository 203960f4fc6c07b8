"""python-can's slcan interface with a chunked serial read.

python-can 4.x's ``slcanBus._read`` reads the serial port one byte per call: ~10 µs of Python
per byte, and the Piper's feedback is ~25 kB/s of slcan text, so the reader thread held the GIL
for a third of a core and delayed the control cycle. This subclass reads everything waiting in
one call and splits it into messages; the port's own timeout is the receive timeout, so a quiet
bus costs one blocking read, not a 1 ms polling loop. Messages keep python-can's form (the
text up to and including the terminator: ``\\r`` for OK, ``\\a`` for ERROR).
"""

from __future__ import annotations

import serial
from can.interfaces.slcan import slcanBus

_OK, _ERROR = 0x0D, 0x07


class ChunkedSlcanBus(slcanBus):
    def _read(self, timeout: float | None) -> str | None:
        port = self.serialPortOrig
        expiry = serial.Timeout(timeout)
        while True:
            message = self._pop_message()
            if message is not None:
                return message
            chunk = port.read(max(1, port.in_waiting))  # blocks up to the port timeout
            if chunk:
                self._buffer.extend(chunk)
            elif expiry.expired():
                return None

    def _pop_message(self) -> str | None:
        buffer = self._buffer
        ends = [i for i in (buffer.find(_OK), buffer.find(_ERROR)) if i >= 0]
        if not ends:
            return None
        end = min(ends) + 1
        message = buffer[:end].decode("ascii", errors="replace")  # garbage fails to parse later
        del buffer[:end]
        return message
