"""Admission: sessions, avatars and clip requests counted when they are asked for.

Every reservation is taken synchronously, before the caller awaits anything, so that
requests arriving together cannot all pass a check that none of them has been counted
in yet; what is reserved is given back when the work ends or fails.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from .auth import Client


class LimitReached(Exception):
    """A reservation past a limit: RESOURCE_EXHAUSTED on gRPC, 429 on REST."""


@dataclass
class Ledger:
    max_sessions: int
    max_avatars: int
    max_clips: int  # clip requests waiting or generating, all clients together
    reserve_sessions: int = 0  # the last of max_sessions and max_avatars are real time's alone:
    reserve_avatars: int = 0  # lockstep crowds cannot take a new real-time stream's place
    held: Counter = field(default_factory=Counter)  # (kind, client name) and (kind, "") for all

    def _take(self, kind: str, client: Client, n: int, total: int, own: int | None, what: str,
              reserve: int = 0) -> None:
        if n <= 0:
            self.held[kind, client.name] += n
            self.held[kind, ""] += n
            return
        reserve = min(reserve, total // 4)  # a small server keeps most of its room for either
        if self.held[kind, ""] + n > total - reserve:
            raise LimitReached(f"the server's limit of {total} {what} is reached" if not reserve else
                               f"the server's {total - reserve} {what} for lockstep streams are taken (the "
                               f"last {reserve} are kept for real-time streams)")
        if own is not None and self.held[kind, client.name] + n > own:
            raise LimitReached(f"key {client.name!r} is at its limit of {own} {what}")
        self.held[kind, client.name] += n
        self.held[kind, ""] += n

    def session(self, client: Client, realtime: bool) -> None:
        self._take("sessions", client, 1, self.max_sessions, client.sessions, "sessions",
                   0 if realtime else self.reserve_sessions)

    def avatars(self, client: Client, n: int, realtime: bool) -> None:
        """n more avatars (negative: fewer)."""
        self._take("avatars", client, n, self.max_avatars, client.avatars, "avatars",
                   0 if realtime else self.reserve_avatars)

    def clip_request(self, client: Client) -> None:
        self._take("clips", client, 1, self.max_clips, client.clips, "clip requests at once")

    def release(self, kind: str, client: Client, n: int = 1) -> None:
        self.held[kind, client.name] -= n
        self.held[kind, ""] -= n

    def count(self, kind: str, client: Client | None = None) -> int:
        return self.held[kind, client.name if client else ""]


@dataclass(eq=False)
class Ticket:
    """What one stream holds: its session and its avatars, given back once."""

    ledger: Ledger
    client: Client
    realtime: bool
    avatars: int = 0
    closed: bool = False

    def grow(self, n: int) -> None:
        """n more avatars (negative: fewer), reserved before they are added."""
        self.ledger.avatars(self.client, n, self.realtime)
        self.avatars += n

    def close(self) -> bool:
        """Give everything back; False if it was given back already."""
        if self.closed:
            return False
        self.closed = True
        self.ledger.release("avatars", self.client, self.avatars)
        self.ledger.release("sessions", self.client)
        return True


def open_session(ledger: Ledger, client: Client, realtime: bool) -> Ticket:
    ledger.session(client, realtime)
    return Ticket(ledger, client, realtime)
