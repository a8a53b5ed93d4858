"""The HMI's users file: who may command the cell from the web page.

One user per line, ``name:scrypt$N$r$p$SALT$HASH`` (salt and hash in hex; ``#``
starts a comment, blank lines are skipped)::

    # made with: controller hmi passwd /etc/cell-controller/hmi-users alice
    alice:scrypt$16384$8$1$5f0c...$9a41...

The hash is ``hashlib.scrypt(password, salt=SALT, n=N, r=r, p=p, dklen=32)`` with a
random 16-byte salt per user. Passwords are never stored or logged. A file that does
not read (a line without ``:``, an unknown scheme, a name given twice) is refused
with its line number, so a typo does not lock everybody out silently.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

SCHEME = "scrypt"
N, R, P = 1 << 14, 8, 1
"""scrypt's cost: 16 MiB and about 50 ms per check."""
DKLEN = 32
SALT_BYTES = 16
NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,31}$")
MAX_PASSWORD_BYTES = 1024


class UsersFileError(ValueError):
    """The users file does not read; the message names the file and the line."""


@dataclass(frozen=True)
class Credential:
    n: int
    r: int
    p: int
    salt: bytes
    digest: bytes

    def encode(self) -> str:
        return f"{SCHEME}${self.n}${self.r}${self.p}${self.salt.hex()}${self.digest.hex()}"

    def matches(self, password: str) -> bool:
        raw = password.encode("utf-8")
        if len(raw) > MAX_PASSWORD_BYTES:
            return False
        got = hashlib.scrypt(
            raw,
            salt=self.salt,
            n=self.n,
            r=self.r,
            p=self.p,
            dklen=len(self.digest),
            maxmem=256 << 20,
        )
        return hmac.compare_digest(got, self.digest)


def hash_password(password: str, salt: bytes | None = None) -> Credential:
    """A new credential for ``password`` (a random salt unless one is given)."""
    raw = password.encode("utf-8")
    if not raw or len(raw) > MAX_PASSWORD_BYTES:
        raise ValueError(f"a password must be 1-{MAX_PASSWORD_BYTES} bytes")
    salt = os.urandom(SALT_BYTES) if salt is None else salt
    digest = hashlib.scrypt(raw, salt=salt, n=N, r=R, p=P, dklen=DKLEN)
    return Credential(N, R, P, salt, digest)


def _parse_credential(text: str) -> Credential:
    parts = text.split("$")
    if len(parts) != 6 or parts[0] != SCHEME:
        raise ValueError(f"must be {SCHEME}$N$r$p$SALT$HASH")
    n, r, p = (int(x) for x in parts[1:4])
    if n < 2 or n & (n - 1) or n > 1 << 20 or not 1 <= r <= 64 or not 1 <= p <= 16:
        raise ValueError("scrypt cost out of range (N a power of two <= 2^20, r 1-64, p 1-16)")
    salt, digest = bytes.fromhex(parts[4]), bytes.fromhex(parts[5])
    if len(salt) < 8 or len(digest) < 16:
        raise ValueError("salt or hash too short")
    return Credential(n, r, p, salt, digest)


def parse_users(text: str, name: str = "users file") -> dict[str, Credential]:
    users: dict[str, Credential] = {}
    for no, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, cred = line.partition(":")
        if not sep:
            raise UsersFileError(f"{name}:{no}: must be NAME:{SCHEME}$...")
        if not NAME_RE.match(user):
            raise UsersFileError(f"{name}:{no}: user name must be 1-32 letters, digits, _ . -")
        if user in users:
            raise UsersFileError(f"{name}:{no}: user {user!r} given twice")
        try:
            users[user] = _parse_credential(cred.strip())
        except ValueError as exc:
            raise UsersFileError(f"{name}:{no}: {exc}") from None
    return users


def load_users(path: str | Path) -> dict[str, Credential]:
    """The users of ``path``; an empty path gives nobody. Raise :class:`UsersFileError`."""
    if not str(path):
        return {}
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UsersFileError(f"{p}: cannot read the HMI users file: {exc}") from None
    return parse_users(text, str(p))


def check_login(users: Mapping[str, Credential], name: str, password: str) -> bool:
    """Whether ``name`` is a user with ``password``; an unknown name costs as much time."""
    cred = users.get(name)
    if cred is None:
        hash_password(password or "x", salt=b"\0" * SALT_BYTES)
        return False
    return cred.matches(password)


def set_password(path: str | Path, name: str, password: str) -> None:
    """Add ``name`` to the users file at ``path``, or replace its password (file mode 0640)."""
    if not NAME_RE.match(name):
        raise UsersFileError(f"user name {name!r} must be 1-32 letters, digits, _ . -")
    p = Path(path)
    lines = p.read_text(encoding="utf-8").splitlines() if p.exists() else []
    parse_users("\n".join(lines), str(p))  # refuse to rewrite a file that does not read
    entry = f"{name}:{hash_password(password).encode()}"
    out, done = [], False
    for line in lines:
        if line.strip().partition(":")[0] == name and not line.strip().startswith("#"):
            out.append(entry)
            done = True
        else:
            out.append(line)
    if not done:
        out.append(entry)
    tmp = p.with_name(p.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write("\n".join(out) + "\n")
    os.replace(tmp, p)
