"""pymavlink's codec for the onboard link: a parser that survives garbage, and the dialect.

The dialect is pymavlink's ``ardupilotmega`` (common plus ArduPilot's messages such as
EKF_STATUS_REPORT); every message PX4 sends is in common, so one codec serves both.
"""

from __future__ import annotations

import logging
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

log = logging.getLogger(__name__)

BAD_DATA_ID = mavlink2.MAVLINK_MSG_ID_BAD_DATA
UNKNOWN_ID = mavlink2.MAVLINK_MSG_ID_UNKNOWN


class PacketParser:
    """Bytes in, MAVLink messages out (pymavlink's ``parse_char`` with ``robust_parsing``).

    ``datagram``: each :meth:`feed` is one whole UDP datagram; whatever is left over after it
    is a truncated packet, dropped (counted in ``truncated``) so that it cannot swallow the
    next datagram. On a byte stream (TCP, serial) a partial packet waits for the rest.

    A packet whose CRC or length is wrong comes out as pymavlink's BAD_DATA; the parser then
    resumes one byte after that packet's start instead of after its claimed length, so one
    corrupted byte cannot hide the valid packets that follow it. On a byte stream the same is
    done after a packet of an unknown message id (whose CRC cannot be checked: garbage that
    happens to start with a magic byte looks like one); a genuine one of those is then
    counted as unknown and its remaining bytes as bad data. ``malformed``
    counts inputs that made the codec raise (the parser is reset then).
    """

    def __init__(self, *, datagram: bool) -> None:
        self.datagram = datagram
        self.truncated = 0
        self.malformed = 0
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True

    def reset(self) -> None:
        """Drop any partial packet."""
        m = self._mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mavlink2.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    def _resync(self, msg: Any) -> bool:
        """Whether to re-scan ``msg``'s bytes after its first: a packet that failed its CRC
        or length check, and, on a byte stream, one with an unknown id (its CRC cannot be
        checked, so it may be garbage that starts with a magic byte)."""
        msg_id = msg.get_msgId()
        if msg_id == BAD_DATA_ID:
            return msg.reason != "Bad prefix" and len(msg.data) > 1
        return msg_id == UNKNOWN_ID and not self.datagram and len(msg.get_msgbuf()) > 1

    def feed(self, data: bytes | bytearray) -> list[Any]:
        """The messages (BAD_DATA included) that ``data`` completes, in order."""
        out: list[Any] = []
        mav = self._mav
        try:
            msg = mav.parse_char(bytearray(data))
            while msg is not None:
                out.append(msg)
                if self._resync(msg):
                    rest = bytes(msg.get_msgbuf()[1:]) + bytes(mav.buf[mav.buf_index:])
                    mav.buf = bytearray(rest)
                    mav.buf_index = 0
                    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
                msg = mav.parse_char(b"")
        except Exception:  # the codec must never take the link down
            self.malformed += 1
            log.debug("MAVLink parser raised; input dropped", exc_info=True)
            self.reset()
            return out
        if self.datagram:
            if mav.buf_len() > 0:
                self.truncated += 1
            self.reset()
        return out
