"""MAVLink 2 signing keys, read the same way by the ground side and the vehicle.

A key file holds 32 raw bytes, 64 hexadecimal characters, or a one-line passphrase (its
SHA-256 is the key, as MAVProxy's ``signing setup`` does).
"""

from __future__ import annotations

import hashlib
import string
from pathlib import Path

from qpsfly.errors import LinkError

__all__ = ["SigningKeyError", "read_signing_key"]


class SigningKeyError(LinkError):
    """A signing key file cannot be read or is not a key."""


def read_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing key file -> 32 bytes (see the module docstring)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(
            f"signing key {path}: cannot read ({exc.strerror or exc})"
        ) from None
    if len(raw) == 32:
        return raw
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(
            f"signing key {path}: {len(raw)} bytes of binary; need 32 raw bytes, 64 hex "
            "characters or a passphrase"
        ) from None
    if not text:
        raise SigningKeyError(f"signing key {path}: file is empty")
    if len(text) == 64 and all(c in string.hexdigits for c in text):
        return bytes.fromhex(text)
    if "\n" in text:
        raise SigningKeyError(f"signing key {path}: a passphrase must be one line")
    return hashlib.sha256(text.encode("utf-8")).digest()
