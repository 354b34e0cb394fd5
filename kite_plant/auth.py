"""Message authentication between the nodes of one run (ROS-free).

The pip build of Fast DDS has no DDS Security, and rclpy's message info carries no
publisher GID, so a node cannot tell from the transport who sent a message: any
process on the domain may publish a state or a command. Each run therefore has a
secret key (32 random bytes, in a file only its user can read), and every state,
command, status and estimate carries an HMAC-SHA256 tag (truncated to 128 bits)
over the signer's role, the resolved topic name, the header stamp and the payload.
A receiver accepts a message only with a valid tag of the role it trusts on that
topic: the controller and the monitor take states only from the ``plant``, the plant
takes commands only from the ``monitor`` when it gates (else the ``controller``), the
estimator takes the applied inputs only from the ``plant``'s status, and the controller
takes estimates (its state, its adapted tree) only from the ``estimator``.

What this does not protect against: a process that can read the key file (the same
user, root, a compromised host) can sign as any role; a captured message replayed
for the same sample carries the genuine input (the stamp check makes it useless for
any other sample); nothing here hides the data (no encryption). See the README's
"Safety against hostile participants".
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from kite_plant.params import SettingsError

ROLES = ('plant', 'controller', 'monitor', 'estimator')
KEY_BYTES = 32
TAG_HEX = 32            # 128 of the 256 bits of HMAC-SHA256 (RFC 2104 section 5)
#: How a tag rides in a JointState's ``header.frame_id``: ``<frame>|hmac:<hex>``.
FRAME_TAG = '|hmac:'
#: The key of the tag in a DiagnosticStatus's values.
STATUS_TAG_KEY = 'hmac'


def write_key(folder: str | os.PathLike[str]) -> Path:
    """Create ``folder`` (mode 0700) holding a new random key file ``run.key`` (0600)."""
    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    path = folder / 'run.key'
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, 'w', encoding='ascii') as f:
        f.write(secrets.token_hex(KEY_BYTES) + '\n')
    os.chmod(path, 0o600)
    return path


def read_key(path: str | os.PathLike[str]) -> bytes:
    """The key in ``path``; refused unless it is a regular file of this user that no
    one else may read or write, holding 64 hex digits."""
    field = 'auth_key_file'
    try:
        info = os.stat(path)
    except OSError as err:
        raise SettingsError(field, str(path), f"a readable key file ({err.strerror})") from None
    if not stat.S_ISREG(info.st_mode):
        raise SettingsError(field, str(path), 'a regular file')
    if info.st_mode & 0o077:
        raise SettingsError(field, str(path), 'a file only its owner can read (mode 0600), '
                            f'found mode {stat.S_IMODE(info.st_mode):04o}')
    if info.st_uid != os.getuid():
        raise SettingsError(field, str(path), "a file owned by this node's user")
    text = Path(path).read_text(encoding='ascii', errors='replace').strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b''
    if len(key) != KEY_BYTES:
        raise SettingsError(field, str(path), f'{2 * KEY_BYTES} hex digits')
    return key


def _payload(role: str, topic: str, stamp_ns: int, parts: Iterable[str],
             values: Sequence[float]) -> bytes:
    text = '\x1f'.join([role, topic, str(int(stamp_ns)), *parts]).encode('utf-8')
    return text + b'\x1e' + struct.pack(f'<{len(values)}d', *(float(v) for v in values))


@dataclass(frozen=True)
class Authenticator:
    """Signs and verifies tags with one run's key."""

    key: bytes

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> 'Authenticator':
        return cls(read_key(path))

    def tag(self, role: str, topic: str, stamp_ns: int, parts: Iterable[str] = (),
            values: Sequence[float] = ()) -> str:
        """The tag of a message: ``parts`` (strings) and ``values`` (floats, compared
        bit for bit) are what the message says besides its stamp."""
        if role not in ROLES:
            raise ValueError(f'role {role!r} is not one of {ROLES}')
        mac = hmac.new(self.key, _payload(role, topic, stamp_ns, parts, values),
                       hashlib.sha256)
        return mac.hexdigest()[:TAG_HEX]

    def verify(self, tag: str | None, role: str, topic: str, stamp_ns: int,
               parts: Iterable[str] = (), values: Sequence[float] = ()) -> bool:
        if not tag or len(tag) != TAG_HEX:
            return False
        return hmac.compare_digest(tag, self.tag(role, topic, stamp_ns, parts, values))


def split_frame(frame_id: str) -> tuple[str, str | None]:
    """``'ship|hmac:ab12...'`` -> ``('ship', 'ab12...')``; no tag -> ``(frame_id, None)``."""
    frame, sep, tag = frame_id.partition(FRAME_TAG)
    return (frame, tag) if sep else (frame_id, None)
