"""Read a MAVLink 2 signing key from a file: the one place a key file is parsed.

The file holds either exactly 64 hexadecimal characters (the 32-byte secret key itself) or any
other text, taken as a passphrase and turned into the key by SHA-256, exactly as MAVProxy's
``signing setup PASSPHRASE`` does, so a passphrase set on a vehicle with MAVProxy and the same
passphrase in a key file give the same key. Leading and trailing whitespace (a trailing newline
from an editor) is stripped first. The key is never logged or put in an error message.

Per-vehicle keys (``signing.keys = "per_vehicle"``): the key file then holds a *master* secret,
and vehicle ``N`` gets its own key, so a frame captured on one vehicle's link is not valid on
another's. The derivation is HKDF-SHA256 (RFC 5869, written here with :mod:`hmac`), salt
:data:`KDF_SALT`, input keying material the 32-byte master key, info ``b"sysid=N"``, 32 bytes of
output; the output's hex, prefixed ``sr1-``, is the vehicle's *passphrase*
(:func:`vehicle_passphrase`) and its SHA-256 the vehicle's key (:func:`vehicle_key`). A passphrase
because MAVProxy's ``signing setup`` takes one (and hashes it with SHA-256); the prefix keeps it
from reading as a 64-hex-character key in a skyrelay key file. ``skyrelay keys derive`` writes the
passphrases out.
"""

from __future__ import annotations

import hashlib
import hmac
import string
from pathlib import Path

from controller.core.errors import InputError
from controller.core.files import MAX_KEY_BYTES, read_user_text

__all__ = ["KDF_SALT", "SIGNING_KEY_BYTES", "hkdf_sha256", "load_signing_key", "parse_signing_key", "vehicle_key",
           "vehicle_passphrase"]

#: Length of a MAVLink 2 signing secret key, bytes.
SIGNING_KEY_BYTES = 32


def parse_signing_key(text: str) -> bytes:
    """The 32-byte key from a key file's text: 64 hex characters, else SHA-256 of the passphrase.

    Raises ``ValueError`` for empty text and for text of 32 or more hex digits that are not
    exactly 64 (a truncated or padded key); :func:`load_signing_key` turns that into an
    :class:`~controller.core.errors.InputError` naming the file.
    """
    stripped = text.strip()
    if not stripped:
        raise ValueError("empty signing key")
    all_hex = all(c in string.hexdigits for c in stripped)
    if all_hex and len(stripped) == 2 * SIGNING_KEY_BYTES:
        return bytes.fromhex(stripped)
    if all_hex and len(stripped) >= SIGNING_KEY_BYTES:
        # a long run of hex digits is a key cut short or padded, not a passphrase: hashing it would
        # give a key no vehicle has, and the mistake would show only as silent vehicles
        raise ValueError(f"{len(stripped)} hex characters")
    return hashlib.sha256(stripped.encode("utf-8")).digest()


def load_signing_key(path: str | Path, field: str = "--signing-key") -> bytes:
    """Read a signing key file (see the module docstring) and return the 32-byte secret key.

    Parameters
    ----------
    path:
        The key file.
    field:
        How the user named the file (CLI option or mission key), for the error line.

    Raises
    ------
    InputError
        The file is missing, unreadable, not a regular file (a device, a FIFO, a directory), larger
        than :data:`~controller.core.files.MAX_KEY_BYTES`, not UTF-8 text, or empty. The message names the file,
        never its contents.
    """
    p = Path(path)
    # a regular file of at most MAX_KEY_BYTES: never a device, a FIFO or a directory
    text = read_user_text(p, field, MAX_KEY_BYTES, "key file")
    try:
        return parse_signing_key(text)
    except ValueError as err:
        found = f", not {err}" if "hex" in str(err) else ""
        raise InputError(field, str(p), f"a non-empty key file (64 hex characters{found}, or a passphrase)") from None


#: HKDF salt of the per-vehicle derivation (a fixed, public domain separator, not a secret).
KDF_SALT = b"skyrelay MAVLink 2 signing v1"
_PASSPHRASE_PREFIX = "sr1-"


def hkdf_sha256(ikm: bytes, salt: bytes, info: bytes, length: int = 32) -> bytes:
    """HKDF with SHA-256 (RFC 5869): extract with ``salt``, expand with ``info`` to ``length`` bytes."""
    if not 0 < length <= 255 * 32:
        raise ValueError("HKDF-SHA256 output is 1 to 8160 bytes")
    prk = hmac.new(salt, ikm, hashlib.sha256).digest()
    out, block = b"", b""
    for counter in range(1, -(-length // 32) + 1):
        block = hmac.new(prk, block + info + bytes([counter]), hashlib.sha256).digest()
        out += block
    return out[:length]


def vehicle_passphrase(master_key: bytes, sysid: int) -> str:
    """The MAVProxy ``signing setup`` passphrase of vehicle ``sysid`` under ``master_key``."""
    if len(master_key) != SIGNING_KEY_BYTES or not 1 <= int(sysid) <= 255:
        raise ValueError("a 32-byte master key and a system id in [1, 255]")
    return _PASSPHRASE_PREFIX + hkdf_sha256(master_key, KDF_SALT, f"sysid={int(sysid)}".encode()).hex()


def vehicle_key(master_key: bytes, sysid: int) -> bytes:
    """Vehicle ``sysid``'s 32-byte signing key: SHA-256 of its passphrase, as MAVProxy computes it."""
    return hashlib.sha256(vehicle_passphrase(master_key, sysid).encode("utf-8")).digest()
