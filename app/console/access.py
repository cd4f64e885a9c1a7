"""Who may do what: the access token, the Origin allow-list, the single-operator control
lease, per-client rate limits and the audit trail.

- Token: random at start (or given); every REST route but the page shell, its static files
  and the API reference, and the WebSocket handshake, need it (``?token=`` or
  ``Authorization: Bearer``). Compared in constant time.
- Origin: a browser's WebSocket handshake must come from an allowed origin (the console's
  own by default): cross-site WebSocket hijacking is the attack, and loopback binding is no
  defence against a page in the surgeon's own browser.
- Lease: one client commands at a time, others observe. Claiming a held lease is refused
  unless it is an explicit takeover, which is announced to the previous holder. The holder's
  disconnect makes the lease stale and the robot HOLDs until someone claims it (re-arms).
  E-STOP is accepted from any authenticated client; everything else needs the lease.
- Audit: every accepted command, refusal, lease change, mode change and alarm gets a sequence
  number, a monotonic time, the client and lease ids, and goes to the session recorder.
"""

from __future__ import annotations

import collections
import hmac
import itertools
import secrets
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sessions.schemas import AuditEntry


def make_token(nbytes: int) -> str:
    return secrets.token_urlsafe(nbytes)


def token_ok(given: str | None, token: str) -> bool:
    return given is not None and hmac.compare_digest(given.encode(), token.encode())


def pick_token(token: str | None, authorization: str | None, x_token: str | None) -> str | None:
    """The token a request shows: ``?token=``, ``Authorization: Bearer`` or ``X-Token``."""
    if token:
        return token
    if authorization and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    return x_token


def check_port_free(host: str, port: int, what: str, option: str) -> None:
    """A clear error if ``host:port`` is taken (before anything starts or prints a URL)."""
    try:
        with socket.create_server((host, port)):
            pass
    except OSError as err:
        raise OSError(
            f"{what}: {host}:{port} is in use or not available ({err.strerror}): choose another "
            f"with {option}"
        ) from None


def default_origins(host: str, port: int) -> set[str]:
    """The console's own origins (the page's, as a browser names it)."""
    hosts = {host, "127.0.0.1", "localhost"} if host in ("127.0.0.1", "localhost") else {host}
    return {f"http://{h}:{port}" for h in hosts} | {f"https://{h}:{port}" for h in hosts}


SAFETY_KINDS = ("mode", "alarm")  # what the operator must never miss


@dataclass
class AuditLog:
    """Thread-safe, bounded in memory; each entry also goes to ``sink`` (the recorder)."""

    keep: int = 2000
    sink: Callable[[AuditEntry], None] | None = None
    _entries: collections.deque = field(default_factory=collections.deque)
    _seq: itertools.count = field(default_factory=itertools.count)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def log(self, kind: str, text: str, client: str = "loop", lease: int | None = None) -> None:
        with self._lock:
            entry = AuditEntry(next(self._seq), time.monotonic(), client, lease, kind, text)
            self._entries.append(entry)
            while len(self._entries) > self.keep:
                self._entries.popleft()
            sink = self.sink
        if sink is not None:
            sink(entry)

    def entries(self) -> list[AuditEntry]:
        with self._lock:
            return list(self._entries)

    def for_page(self, n: int = 12, safety: int = 6, scan: int = 400) -> list[AuditEntry]:
        """The page's event list: the newest ``n`` entries worth showing, of which the newest
        ``safety`` mode changes and alarms (E-STOP included) are always among them, however
        many other entries came since (a flood of refusals cannot push an E-STOP out)."""
        shown = [e for e in self.tail(scan) if e.kind != "accepted"]
        kept = [e for e in shown if e.kind in SAFETY_KINDS][-safety:]
        others = [e for e in shown if e.kind not in SAFETY_KINDS][-(n - len(kept)) :]
        return sorted(kept + others, key=lambda e: e.seq)

    def tail(self, n: int) -> list[AuditEntry]:
        """The last ``n`` entries, oldest first (without copying the whole log)."""
        with self._lock:
            return list(itertools.islice(reversed(self._entries), n))[::-1]


@dataclass
class RateLimiter:
    """Token bucket per client: ``rate`` per second sustained, ``burst`` at once."""

    rate: float
    burst: int
    _buckets: dict[str, tuple[float, float]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def allow(self, client: str, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            level, last = self._buckets.get(client, (float(self.burst), now))
            level = min(float(self.burst), level + (now - last) * self.rate)
            ok = level >= 1.0
            self._buckets[client] = (level - 1.0 if ok else level, now)
            return ok

    def forget(self, client: str) -> None:
        with self._lock:
            self._buckets.pop(client, None)


@dataclass
class RefusalSummary:
    """Refusals of unauthenticated or invalid input are summarised, never one audit entry per
    attempt: per (client, kind) the first in each ``window_s`` is audited, the rest are counted
    and reported with the next one audited ("... and 57 more like it"). Bounded in keys."""

    window_s: float
    max_keys: int = 1024
    clock: Callable[[], float] = time.monotonic  # [s]
    _windows: dict[tuple[str, str], tuple[float, int]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def admit(self, client: str, kind: str, now: float | None = None) -> int | None:
        """None: counted, not audited; else audit now (with this many counted since)."""
        now = self.clock() if now is None else now
        key = (client, kind)
        with self._lock:
            start, counted = self._windows.get(key, (float("-inf"), 0))
            if now - start < self.window_s:
                self._windows[key] = (start, counted + 1)
                return None
            self._windows.pop(key, None)  # re-inserted last: the dict stays in age order
            self._windows[key] = (now, 0)
            while len(self._windows) > self.max_keys:
                self._windows.pop(next(iter(self._windows)))
            return counted

    def audit(self, log: Callable[[str, str, str], None], client: str, kind: str, text: str):
        """``log("refused", text, client)`` if admitted, the count of the others appended."""
        counted = self.admit(client, kind)
        if counted is not None:
            log("refused", text + (f" (and {counted} more like it)" if counted else ""), client)


class LeaseError(PermissionError):
    pass


@dataclass
class Lease:
    """The single-operator control lease."""

    audit: AuditLog
    notify: Callable[[str, dict], None] = lambda client, msg: None  # -> one client's socket
    holder: str | None = None
    lease_id: int = 0
    stale: bool = False  # the holder went away: the robot holds until someone claims it
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def claim(self, client: str, takeover: bool = False) -> int:
        with self._lock:
            previous = self.holder
            if previous == client and not self.stale:
                return self.lease_id
            if previous is not None and not self.stale and not takeover:
                raise LeaseError(
                    f"the lease is held by {previous}: take over explicitly to command"
                )
            self.lease_id += 1
            self.holder, self.stale = client, False
            lease = self.lease_id
        if previous is not None and previous != client:
            text = f"{client} took the lease over from {previous}"
        else:
            text = f"{client} claimed the lease"
        self.audit.log("lease", text, client, lease)
        if previous is not None and previous != client:
            self.notify(previous, {"type": "lease_lost", "by": client, "lease": lease})
        return lease

    def release(self, client: str) -> None:
        with self._lock:
            if self.holder != client:
                raise LeaseError("you do not hold the lease")
            self.holder, lease = None, self.lease_id
        self.audit.log("lease", f"{client} released the lease", client, lease)

    def disconnected(self, client: str) -> bool:
        """The client went away; True if it held the lease (which is now stale)."""
        with self._lock:
            if self.holder != client or self.stale:
                return False
            self.stale, lease = True, self.lease_id
        self.audit.log("lease", f"{client} disconnected: the lease is stale", client, lease)
        return True

    def check(self, client: str) -> int:
        """The lease id if ``client`` may command now, else ``LeaseError`` with the reason."""
        with self._lock:
            if self.holder == client and not self.stale:
                return self.lease_id
            if self.stale:
                raise LeaseError("the lease is stale (its holder disconnected): claim it to re-arm")
            if self.holder is None:
                raise LeaseError("no lease: claim the lease to command the robot")
            raise LeaseError(f"observer: {self.holder} holds the lease")

    def held_by(self, client: str) -> int | None:
        """The lease id if ``client`` holds a live lease, else None (for its audit entries)."""
        with self._lock:
            return self.lease_id if self.holder == client and not self.stale else None

    def status(self, client: str) -> dict:
        with self._lock:
            return {
                "holder": self.holder,
                "lease": self.lease_id,
                "stale": self.stale,
                "you": self.holder == client and not self.stale,
            }
