"""MAVLink 2 message signing with the key ArduSub is set up with (used by the daemon's link and
by the simulated vehicle).

A key file holds the 32-byte secret key: either the 32 raw bytes, or 64 hexadecimal digits
(whitespace around them ignored). Ground stations derive the key from a passphrase as its
SHA-256 (QGroundControl, MAVProxy's `signing setup`): the hex form of that digest is
`printf %s "$PASSPHRASE" | sha256sum | cut -c1-64`.

Signed, a MAVLink object signs what it packs (pymavlink: the header's incompat flag, a link id,
a 48-bit timestamp in 10 us units since 2015 that only grows, and the first 6 bytes of
SHA-256(key + message)) and refuses, when it decodes, every message without a valid signature
(an unknown key, a replayed timestamp) except the ones `allow` lets through: pymavlink raises
"Invalid signature", which robust parsing turns into BAD_DATA.
"""
from __future__ import annotations

import string
import time
from pathlib import Path
from typing import Callable

KEY_BYTES = 32
_EPOCH_2015 = 1420070400        # the signing timestamp's origin, Unix time


def read_key(path: str | Path) -> bytes:
    """The 32-byte key in `path`; ValueError says what is wrong with the file."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ValueError(f"{p}: cannot read: {e.strerror or e}") from None
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES and all(chr(c) in string.hexdigits for c in text):
        return bytes.fromhex(text.decode())
    raise ValueError(f"{p}: expected the 32-byte key (32 raw bytes or 64 hex digits), got {len(data)} bytes")


def sign(mav, key: bytes, *, outgoing: bool, allow: Callable[[int], bool] | None = None,
         link_id: int = 0) -> None:
    """Set a pymavlink MAVLink object up with `key`: sign what it packs (`outgoing`) and accept
    on decoding only validly signed messages, or those whose id `allow(msg_id)` admits (the
    callback also sees every refusal: count there)."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink signing key has {KEY_BYTES} bytes, got {len(key)}")
    sg = mav.signing        # (what mavutil's setup_signing does to its connection's MAVLink)
    sg.secret_key = key
    sg.sign_outgoing = outgoing
    sg.allow_unsigned_callback = ((lambda _mav, msg_id: allow(msg_id)) if allow is not None
                                  else (lambda _mav, _msg_id: False))
    sg.link_id = link_id
    sg.timestamp = int(max(time.time() - _EPOCH_2015, 0.0) * 100_000)    # 10 us units
