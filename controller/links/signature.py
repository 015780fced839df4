"""MAVLink 2 message signing for the mock: accept or reject each received frame, sign what is sent.

Follows the MAVLink signing specification: a signed frame carries link id (1 byte), a 48-bit
timestamp in 10 microsecond units since 2015-01-01 00:00 UTC, and the first 6 bytes of
``SHA-256(secret_key + frame_without_signature)``. A frame is accepted when its signature matches
and its timestamp is newer than the last one accepted on its stream ``(link_id, sysid, compid)``;
a stream seen for the first time must not be more than one minute behind the vehicle's clock.
The stream's timestamp advances only after the signature has been checked, so a forged frame
cannot poison a stream (pymavlink's own check updates it before the signature test, which is why
the mock checks here and decodes with pymavlink's checking switched off).

With a key, unsigned or wrongly signed frames are dropped, except the message ids ArduPilot's
``accept_unsigned_callback`` (``GCS_Signing.cpp``) lets through on a non-USB link: RADIO_STATUS
and RADIO, sent unsigned by telemetry radios.
"""

from __future__ import annotations

import hashlib
import hmac
import time

__all__ = [
    "ACCEPT_UNSIGNED_MSG_IDS",
    "SIGNING_EPOCH_UNIX_S",
    "SignatureChecker",
    "signing_timestamp_now",
]

#: 2015-01-01T00:00:00Z as a Unix time, the signing timestamp's epoch.
SIGNING_EPOCH_UNIX_S = 1_420_070_400
#: Signing timestamps count 10 microsecond units.
SIGNING_UNITS_PER_S = 100_000
#: A new stream may start at most one minute behind the local clock.
NEW_STREAM_MAX_AGE_UNITS = 60 * SIGNING_UNITS_PER_S
#: RADIO_STATUS (109) and RADIO (166): ArduPilot's accept-unsigned list.
ACCEPT_UNSIGNED_MSG_IDS = frozenset({109, 166})

_SIGNATURE_BLOCK_LEN = 13
_MAVLINK2_STX = 0xFD
_IFLAG_SIGNED = 0x01


def signing_timestamp_now() -> int:
    """The current signing timestamp (10 us units since 2015-01-01 UTC) from the wall clock."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * SIGNING_UNITS_PER_S)


class SignatureChecker:
    """Per-vehicle receive-side signing state: key, local clock and per-stream timestamps.

    Parameters
    ----------
    secret_key:
        The 32-byte shared secret.
    """

    def __init__(self, secret_key: bytes) -> None:
        if len(secret_key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        self._key = bytes(secret_key)
        self.timestamp = signing_timestamp_now()
        self.streams: dict[tuple[int, int, int], int] = {}
        self.accepted = 0
        self.rejected = 0

    def tick(self) -> int:
        """Advance the local clock to the wall clock (never backwards); returns it."""
        now = signing_timestamp_now()
        if now > self.timestamp:
            self.timestamp = now
        return self.timestamp

    def accept(self, frame: bytes | bytearray, msg_id: int) -> tuple[bool, bool]:
        """Judge a received, CRC-valid frame (header to signature).

        Returns ``(act, authenticated)``: whether to act on it, and whether it carried a valid
        signature. Only authenticated frames may redirect the vehicle's telemetry: a RADIO_STATUS
        let through unsigned must not let a stranger take the telemetry stream.
        """
        authenticated = self._check(frame)
        act = authenticated or msg_id in ACCEPT_UNSIGNED_MSG_IDS
        if act:
            self.accepted += 1
        else:
            self.rejected += 1
        return act, authenticated

    def _check(self, frame: bytes | bytearray) -> bool:
        if len(frame) < 12 + _SIGNATURE_BLOCK_LEN or frame[0] != _MAVLINK2_STX:
            return False
        if not frame[2] & _IFLAG_SIGNED:
            return False
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return False
        link_id = frame[-13]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if last is not None:
            if stamp <= last:
                return False  # replay, or an old frame delivered late
        elif stamp + NEW_STREAM_MAX_AGE_UNITS < self.timestamp:
            return False
        self.streams[stream] = stamp
        if stamp > self.timestamp:
            self.timestamp = stamp
        return True
