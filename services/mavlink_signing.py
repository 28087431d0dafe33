"""MAVLink 2 signing on the vehicle link, as PX4 signs and checks it (src/modules/mavlink/mavlink_sign_control.cpp).

With a key, every frame a side sends carries PX4's signature (HMAC-SHA256 over the frame, a link id and a
timestamp, pymavlink's implementation), and of the frames it receives only correctly signed ones are taken, but
for the unsigned ones PX4 accepts on every link: HEARTBEAT and RADIO_STATUS (``unsigned_messages``). The key is
32 random bytes, kept as 64 hex digits in a 0600 file (services.certs writes ``mavlink.key`` beside the TLS
identities); both ends of the link need the same one.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

KEY_BYTES = 32
UNSIGNED_ACCEPTED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
"""What PX4 takes unsigned once signing is on (mavlink_sign_control.cpp, ``unsigned_messages``)."""


def write_key(path: Path) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
    return path


def read_key(path: str) -> bytes:
    """The key in ``path``; a ValueError naming the file and what it must hold otherwise."""
    try:
        text = Path(path).read_text().strip()
        key = bytes.fromhex(text)
    except OSError as e:
        raise ValueError(f"mavlink_signing_key={path!r}: {e.strerror or e}") from None
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise ValueError(f"mavlink_signing_key={path!r} must hold {KEY_BYTES} bytes as {2 * KEY_BYTES} hex digits "
                         "(python -m services.certs writes one)")
    return key


def sign(conn: Any, key: bytes) -> None:
    """Sign what ``conn`` (a pymavlink connection) sends, and take only signed frames but PX4's unsigned few."""
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda _mav, msg_id: msg_id in UNSIGNED_ACCEPTED)


def rejected(conn: Any) -> int:
    """Frames ``conn`` dropped for a missing or wrong signature."""
    signing = conn.mav.signing
    return int(signing.reject_count) if signing.secret_key is not None else 0
