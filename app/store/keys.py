"""API keys hashed at rest: create, revoke, list, verify. The plaintext exists only in ``create``'s return."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Sequence
from enum import StrEnum

from sqlalchemy import exists, select
from sqlalchemy.orm import Session

from app.store.models import ApiKey, utcnow

PREFIX = "ssk"


class KeyCheck(StrEnum):
    VALID = "valid"
    REVOKED = "revoked"
    UNKNOWN = "unknown"


def _hash(salt: str, secret: str) -> str:
    return hashlib.sha256(bytes.fromhex(salt) + secret.encode()).hexdigest()


def split_key(token: str) -> tuple[str, str] | None:
    """``(key_id, secret)`` of a well-formed key, else None."""
    parts = token.split("_", 2)
    if len(parts) != 3 or parts[0] != PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


class ApiKeyRepository:
    """Flushes, never commits (the caller's boundary does)."""

    def __init__(self, session: Session) -> None:
        self.session = session

    def create(self, name: str) -> tuple[ApiKey, str]:
        """A new key; returns the row and the plaintext ``ssk_<key_id>_<secret>`` (shown once)."""
        key_id = secrets.token_hex(4)
        secret = secrets.token_urlsafe(32)
        salt = secrets.token_hex(16)
        row = ApiKey(key_id=key_id, name=name, salt=salt, secret_hash=_hash(salt, secret))
        self.session.add(row)
        self.session.flush()
        return row, f"{PREFIX}_{key_id}_{secret}"

    def find(self, ident: str) -> ApiKey | None:
        """By key id, whole key, or numeric row id.

        The key id comes first: it is 8 hex digits, so about one in 43 is all decimal digits and would
        otherwise be read as a row id (``keys revoke 97242190`` found nothing).
        """
        parts = split_key(ident)
        key_id = parts[0] if parts else ident
        row = self.session.scalars(select(ApiKey).where(ApiKey.key_id == key_id)).first()
        if row is None and ident.isdigit():
            row = self.session.get(ApiKey, int(ident))
        return row

    def revoke(self, row: ApiKey) -> None:
        if row.revoked_at is None:
            row.revoked_at = utcnow()
            self.session.flush()

    def all(self) -> Sequence[ApiKey]:
        return self.session.scalars(select(ApiKey).order_by(ApiKey.id)).all()

    def any(self) -> bool:
        """Whether any key was ever created (revoked ones count: revoking the last must not open writes)."""
        return bool(self.session.scalar(select(exists().where(ApiKey.id.is_not(None)))))

    def check(self, token: str) -> KeyCheck:
        parts = split_key(token)
        if parts is None:
            return KeyCheck.UNKNOWN
        row = self.session.scalars(select(ApiKey).where(ApiKey.key_id == parts[0])).first()
        if row is None:
            _hash("00" * 16, parts[1])  # about the same work whether or not the id exists
            return KeyCheck.UNKNOWN
        if not hmac.compare_digest(_hash(row.salt, parts[1]), row.secret_hash):
            return KeyCheck.UNKNOWN
        return KeyCheck.REVOKED if row.revoked_at is not None else KeyCheck.VALID
