"""Read a MAVLink 2 signing key from a file: the one place a key file is parsed.

The file holds either exactly 64 hexadecimal characters (the 32-byte secret key itself) or any
other text, taken as a passphrase and turned into the key by SHA-256, exactly as MAVProxy's
``signing setup PASSPHRASE`` does, so a passphrase set on a vehicle with MAVProxy and the same
passphrase in a key file give the same key. Leading and trailing whitespace (a trailing newline
from an editor) is stripped first. The key is never logged or put in an error message.
"""

from __future__ import annotations

import hashlib
import string
from pathlib import Path

from controller.core.errors import InputError

__all__ = ["SIGNING_KEY_BYTES", "load_signing_key", "parse_signing_key"]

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
        The file is missing, unreadable, not UTF-8 text, or empty. The message names the file,
        never its contents.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(field, str(p), "an existing key file") from None
    except IsADirectoryError:
        raise InputError(field, str(p), "a key file, not a directory") from None
    except UnicodeDecodeError:
        raise InputError(field, str(p), "a text file with 64 hex characters or a passphrase") from None
    except OSError as err:
        raise InputError(field, str(p), f"a readable key file ({err.strerror})") from None
    try:
        return parse_signing_key(text)
    except ValueError as err:
        found = f", not {err}" if "hex" in str(err) else ""
        raise InputError(field, str(p), f"a non-empty key file (64 hex characters{found}, or a passphrase)") from None
