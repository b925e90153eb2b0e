"""Per-robot bearer tokens of `helios serve`: a JSON file of SHA-256 hashes, never the tokens.

``{"tokens": [{"robot": "r1", "scope": "write", "sha256": "...", "created": "..."}]}``. A token is
32 random bytes (URL-safe base64); only its hash is stored, so the file can be read by the service
without giving anyone a usable token. ``write`` includes ``read``.
"""

from __future__ import annotations

import hashlib
import json
import re
import secrets
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

SCOPES = ("read", "write")
_ROBOT = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


@dataclass(frozen=True)
class Grant:
    robot: str
    scope: str  # "read" or "write"

    def allows(self, scope: str) -> bool:
        return self.scope == "write" or scope == "read"


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def add_token(path: Path, robot: str, scope: str) -> str:
    """Append a new token for ``robot`` to the file (created if missing); returns the token."""
    from helios_lpr.atomic import write_text

    if not _ROBOT.fullmatch(robot):
        raise ValueError(f"robot name {robot!r}: 1-64 letters, digits, '_', '.', '-'")
    if scope not in SCOPES:
        raise ValueError(f"scope {scope!r}: choose read or write")
    entries = _entries(path) if path.exists() else []
    token = secrets.token_urlsafe(32)
    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    entries.append(
        {"robot": robot, "scope": scope, "sha256": token_hash(token), "created": created}
    )
    write_text(path, json.dumps({"tokens": entries}, indent=1))
    path.chmod(0o600)
    return token


def _entries(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text())
        entries = data["tokens"]
        for e in entries:
            if e["scope"] not in SCOPES or not isinstance(e["sha256"], str):
                raise ValueError(f"scope {e['scope']!r}")
            _ = e["robot"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a token file of helios token add ({exc})") from exc
    return entries


def load_grants(path: Path) -> dict[str, Grant]:
    """sha256 of a token -> what it grants."""
    return {e["sha256"]: Grant(e["robot"], e["scope"]) for e in _entries(path)}


class TokenStore:
    """The token file, re-read when it changes (a robot added without restarting the service)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._stamp: tuple[int, int] | None = None
        self._grants: dict[str, Grant] = {}
        self._reload()

    def _reload(self) -> None:
        stat = self.path.stat()
        stamp = (stat.st_mtime_ns, stat.st_size)
        if stamp != self._stamp:
            self._grants, self._stamp = load_grants(self.path), stamp

    def grant(self, token: str | None) -> Grant | None:
        """What a presented token grants (None: no such token)."""
        if not token:
            return None
        try:
            self._reload()
        except (OSError, ValueError):
            pass  # keep serving with the last good file
        return self._grants.get(token_hash(token))
