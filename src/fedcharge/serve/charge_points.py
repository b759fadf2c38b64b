"""The charge points a CSMS lets in: ``fedcharge serve --charge-points FILE``.

FILE is plain text, one charge point a line::

    # id            password hash (optional)                 defaults (optional)
    cp-001          pbkdf2_sha256$600000$<salt>$<hash>       capacity_kwh=60 ev=3
    garage-7                                                 soc=0.4 departure=07:00

Its id (the last segment of the WebSocket URL ``ws://HOST:PORT/<id>``), then optionally the hash of its
password for OCPP security profiles 1 and 2 (HTTP Basic auth; ``fedcharge hash-password`` prints it, no plain
password is stored), then optionally ``key=value`` defaults the CSMS uses where the charger does not send a
value the policy needs (:data:`DEFAULT_KEYS`). ``#`` starts a comment; blank lines are skipped. A line that is
not of this form is refused with its file and line number (:class:`ChargePointsError`).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

#: prefix of a password hash: PBKDF2-HMAC-SHA256 (hashlib), its iterations, salt and digest in base64
HASH_SCHEME = "pbkdf2_sha256"
HASH_ITERATIONS = 600_000
#: the defaults a line may give: what the policy needs and a charger may not send, with their units
DEFAULT_KEYS = {
    "ev": "the fleet EV (index) that charges here: its battery, charger and user type (a fleet run)",
    "user_type": "the user type of the EV (a run of user types): its anxious duration and SoC_d range",
    "capacity_kwh": "battery capacity, kWh",
    "charger_kw": "the charger's power, kW (charge and discharge)",
    "soc": "SoC at plug-in where the charger sends none, fraction of capacity",
    "soc_departure": "SoC the user wants at departure, fraction of capacity",
    "departure": "departure time of day where the charger sends none, HH:MM (the next such time)",
}
_ID = re.compile(r"^[A-Za-z0-9._:*+@|-]{1,48}$")  # OCPP identityString characters, at most 48


class ChargePointsError(ValueError):
    """A charge-point file that cannot be read: one line, naming the file and line."""


@dataclass(frozen=True)
class ChargePointEntry:
    """One line of the file: the charge point's id, its password hash (None: no Basic auth) and its defaults."""

    id: str
    password_hash: str | None = None
    defaults: dict[str, str] = field(default_factory=dict)

    def check_password(self, password: str | None) -> bool:
        """Whether ``password`` is this charge point's (True for any where the line holds no hash)."""
        if self.password_hash is None:
            return True
        return password is not None and verify_password(password, self.password_hash)


def hash_password(password: str, *, iterations: int = HASH_ITERATIONS, salt: bytes | None = None) -> str:
    """``pbkdf2_sha256$<iterations>$<salt>$<digest>`` of ``password`` (a fresh 16-byte salt unless given)."""
    if not password:
        raise ValueError("an empty password")
    salt = os.urandom(16) if salt is None else salt
    digest = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    b64 = lambda b: base64.b64encode(b).decode().rstrip("=")  # noqa: E731
    return f"{HASH_SCHEME}${iterations}${b64(salt)}${b64(digest)}"


def verify_password(password: str, stored: str) -> bool:
    """Whether ``password`` hashes to ``stored`` (:func:`hash_password`'s format), in constant time."""
    try:
        scheme, iterations, salt, digest = stored.split("$")
        if scheme != HASH_SCHEME:
            return False
        pad = lambda s: s + "=" * (-len(s) % 4)  # noqa: E731
        want = base64.b64decode(pad(digest))
        got = hashlib.pbkdf2_hmac("sha256", password.encode(), base64.b64decode(pad(salt)), int(iterations))
    except ValueError:
        return False
    return hmac.compare_digest(got, want)


def read_charge_points(path: str | os.PathLike[str]) -> dict[str, ChargePointEntry]:
    """The charge points of ``path`` by id (:class:`ChargePointsError` on a line that is not one)."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ChargePointsError(f"{p}: cannot read the charge-point file ({exc})") from None
    out: dict[str, ChargePointEntry] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{p}:{n}"
        cp_id, *rest = line.split()
        if not _ID.match(cp_id):
            raise ChargePointsError(f"{where}: {cp_id!r} is not a charge point id "
                                    "(1-48 of A-Z a-z 0-9 . _ - : * + @ |)")
        if cp_id in out:
            raise ChargePointsError(f"{where}: charge point {cp_id!r} is listed twice")
        password_hash = None
        if rest and rest[0].startswith(HASH_SCHEME + "$"):
            password_hash = rest.pop(0)
            if password_hash.count("$") != 3:
                raise ChargePointsError(f"{where}: a password hash is {HASH_SCHEME}$ITERATIONS$SALT$HASH "
                                        "(`fedcharge hash-password` prints one)")
        defaults: dict[str, str] = {}
        for item in rest:
            key, sep, value = item.partition("=")
            if not sep or key not in DEFAULT_KEYS or not value:
                raise ChargePointsError(f"{where}: {item!r}: a default is KEY=VALUE with KEY one of "
                                        f"{', '.join(DEFAULT_KEYS)} (a password hash goes right after the id)")
            defaults[key] = value
        out[cp_id] = ChargePointEntry(cp_id, password_hash, defaults)
    if not out:
        raise ChargePointsError(f"{p}: lists no charge point (one id a line)")
    return out
