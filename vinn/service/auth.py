"""API keys: who a request comes from, read from a file and reloaded on SIGHUP.

A line of the file is `[NAME] KEY [sessions=N] [avatars=N] [clips=N] [skeletons=N]`, in
words split at white space: a key holding spaces, quotes or a leading `#` is written in
quotes ('...', or "..." with \" and \\ inside); `#` starts a comment only where a word
starts, so that base64 keys (`=`, `+`, `/`) and keys holding `#` need no quotes. The name
(never the key) is what logs, metrics and errors show; a key given alone is named by the
start of its SHA-256. Keys are compared as digests in constant time, every key every
time, so that a caller learns nothing from how long a refusal takes.
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("vinn.auth")
QUOTAS = ("sessions", "avatars", "clips", "skeletons")
PROBES = ("/healthz", "/readyz")  # always open: the orchestrator has no key
ONE_KEY = "more than one Authorization header: a request carries one key"  # REST and gRPC refuse alike


@dataclass(frozen=True)
class Client:
    """Who a request comes from, and what it may hold at once."""

    name: str
    sessions: int | None = None  # None: only the server's own limits
    avatars: int | None = None
    clips: int | None = None
    skeletons: int | None = None
    digest: bytes = field(default=b"", repr=False, compare=False)  # of its key: what a reload revokes by


ANONYMOUS = Client("anonymous")


def _digest(secret: str) -> bytes:
    return hashlib.sha256(secret.encode()).digest()


_WORD = re.compile(r'"((?:[^"\\]|\\.)*)"|\'([^\']*)\'|(\S+)')


def _words(line: str, n: int) -> list[str]:
    """A line's words: "double" (with \\" and \\\\ inside) or 'single' quoted, or bare; a bare
    word starting with # starts a comment."""
    out = []
    for m in _WORD.finditer(line):
        double, single, bare = m.groups()
        if bare is not None:
            if bare.startswith("#"):
                break
            if bare[0] in "\"'":
                raise ValueError(f"line {n}: a quote is not closed")
            out.append(bare)
        else:
            out.append(re.sub(r"\\(.)", r"\1", double) if double is not None else single)
    return out


def parse_keys(text: str, defaults: dict[str, int]) -> dict[bytes, Client]:
    """The keys of a keys file, by digest; a malformed line is an error naming the line
    (and never quoting it: the line holds a key)."""
    out: dict[bytes, Client] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        words = _words(raw, n)
        if not words:
            continue
        limits = dict(defaults)
        plain = []
        for w in words:
            k, eq, v = w.partition("=")
            if eq and k in QUOTAS:  # anything else with an "=" is a name or a key (base64)
                if not v.isdigit() or int(v) < 1:
                    raise ValueError(f"line {n}: {k} must be a positive whole number")
                limits[k] = int(v)
            else:
                plain.append(w)
        if len(plain) not in (1, 2):
            raise ValueError(f"line {n}: expected [NAME] KEY and settings ({', '.join(QUOTAS)}), got "
                             f"{len(plain)} other words (quote a key that holds spaces)")
        key = plain[-1]
        if len(key) < 16 or not key.isprintable():
            raise ValueError(f"line {n}: a key needs at least 16 printable characters")
        name = plain[0] if len(plain) == 2 else f"key-{hashlib.sha256(key.encode()).hexdigest()[:8]}"
        if _digest(key) in out:
            raise ValueError(f"line {n}: the same key twice")
        out[_digest(key)] = Client(name, **limits, digest=_digest(key))
    if not out:
        raise ValueError("no keys in the file")
    return out


class Keys:
    """The keys in force. Without a file everyone is ANONYMOUS and nothing is refused."""

    def __init__(self, path: str | None, defaults: dict[str, int]):
        self.path, self.defaults = path, defaults
        self.keys: dict[bytes, Client] = {}
        if path:
            self.keys = parse_keys(Path(path).read_text(), defaults)

    @property
    def required(self) -> bool:
        return self.path is not None

    def reload(self) -> bool:
        """SIGHUP: the file read again; a bad file keeps the keys in force (and says why)."""
        if not self.path:
            return False
        try:
            self.keys = parse_keys(Path(self.path).read_text(), self.defaults)
        except (OSError, ValueError) as e:  # UnicodeDecodeError is a ValueError
            why = e.strerror if isinstance(e, OSError) else "not UTF-8" if isinstance(e, UnicodeDecodeError) else e
            log.error("api keys not reloaded, the old ones stay: %s", why)
            return False
        log.info("api keys reloaded: %d keys", len(self.keys))
        return True

    def valid(self, client: Client) -> bool:
        """Whether a client's key is still in force (after a reload)."""
        return not self.required or client.digest in self.keys

    def client(self, authorization: str | None) -> Client | None:
        """The client of an `Authorization: Bearer KEY` value; None if it is not a key."""
        if not self.required:
            return ANONYMOUS
        scheme, _, token = (authorization or "").partition(" ")
        presented = _digest(token.strip()) if scheme.lower() == "bearer" else b"\0" * 32
        found = None
        for digest, c in self.keys.items():  # no early exit: every key is compared
            if hmac.compare_digest(digest, presented):
                found = c
        return found
