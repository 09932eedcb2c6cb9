"""Command authority at the bridge: it obeys exactly one engine, the one whose liveliness token it bound to.

Defence in depth, with or without TLS (PROTOCOL.md, "Command authority"). Any Zenoh peer can put well-formed
command frames on umm/<robot>/commands; the bridge applies only those that

1. come from the bound commander (frame epoch = the epoch in the engine's liveliness token
   umm/<robot>/alive/engine/<epoch as 8 hex digits>; read-only watchers, "-ro", never command),
2. answer one of this bridge's sensor frames (sensor_epoch = the bridge's epoch),
3. answer the current or a recent sensor frame (answers within `answers_window` frames of the newest sampled).

Bind rules: unbound and exactly one commanding engine token present -> bind to it. Its token disappears ->
unbind (the watchdog then puts the rig safe within 50 ms) and bind again by the same rule. A second commanding
token while bound, or frames of any other epoch, is a would-be second commander ("rival"): refused, counted and
reported in the bridge's status (epoch, token, frames, first/last seen). Two or more tokens while unbound:
contended, nobody is bound until only one is left.

Pure (no Zenoh): the bridge feeds it token events and frames. Thread-safe: Zenoh calls back on its own threads.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass

from hardware_bridge import protocol as P

#: the last chunk of an engine's liveliness key: 8 hex digits, "-ro" for a read-only watcher
_ENGINE_ID = re.compile(r"^([0-9a-f]{8})(-ro)?$")
MAX_RIVALS = 32  #: rivals tracked by epoch; more are counted under "other"


def parse_engine_token(key: str) -> tuple[int, bool] | None:
    """(epoch, read_only) of an engine liveliness key umm/<robot>/alive/engine/<8 hex>[-ro]; None if malformed."""
    m = _ENGINE_ID.match(key.rsplit("/", 1)[-1])
    return None if m is None else (int(m.group(1), 16), m.group(2) is not None)


@dataclass
class Rival:
    """A would-be second commander: an engine token or command frames of an epoch the bridge is not bound to."""

    epoch: int
    token: bool = False  #: its commanding liveliness token is present now
    frames: int = 0  #: command frames of this epoch refused
    first_seen: float = 0.0  #: time.time()
    last_seen: float = 0.0

    def as_dict(self) -> dict[str, object]:
        return {
            "engine": f"{self.epoch:08x}",
            "token": self.token,
            "frames": self.frames,
            "first_seen_unix": self.first_seen,
            "last_seen_unix": self.last_seen,
        }


class CommandAuthority:
    """Which engine the bridge obeys, and the verdict on every command frame (module docstring)."""

    def __init__(self, answers_window: int = 5) -> None:
        if answers_window < 0:
            raise ValueError(f"answers_window = {answers_window}: must be >= 0 frames")
        self.answers_window = answers_window
        self._lock = threading.Lock()
        self.tokens: set[int] = set()  #: epochs of the commanding engine tokens present
        self.bound: int | None = None
        self.bound_since: float | None = None  #: time.time()
        self.binds = 0  #: times the bridge bound to an engine
        self.unbinds = 0
        self.rivals: dict[int, Rival] = {}
        self.other_rival_frames = 0  #: frames of rivals beyond MAX_RIVALS
        self.refused = dict.fromkeys(P.AUTHORITY_REASONS, 0)

    # ------------------------------------------------------------------------------------ tokens
    def token_put(self, key: str) -> None:
        """An engine liveliness token appeared (history included)."""
        parsed = parse_engine_token(key)
        if parsed is None or parsed[1]:
            return  # read-only watchers never command; a malformed id cannot be bound
        with self._lock:
            self.tokens.add(parsed[0])
            self._rebind()
            if parsed[0] != self.bound:
                self._rival(parsed[0]).token = True

    def token_delete(self, key: str) -> None:
        """An engine liveliness token disappeared (the engine ended, was killed or its link lease expired)."""
        parsed = parse_engine_token(key)
        if parsed is None or parsed[1]:
            return
        with self._lock:
            self.tokens.discard(parsed[0])
            if parsed[0] in self.rivals:
                self.rivals[parsed[0]].token = False
            if self.bound == parsed[0]:
                self.bound, self.bound_since = None, None
                self.unbinds += 1
            self._rebind()

    def _rebind(self) -> None:
        if self.bound is None and len(self.tokens) == 1:
            (epoch,) = self.tokens
            self.bound, self.bound_since = epoch, time.time()
            self.binds += 1
            self.rivals.pop(epoch, None)  # refused while unbound (a race with the token's arrival), not a rival
            for e in self.tokens - {epoch}:
                self._rival(e).token = True

    def _rival(self, epoch: int) -> Rival:
        r = self.rivals.get(epoch)
        if r is None:
            now = time.time()
            r = Rival(epoch, first_seen=now, last_seen=now)
            if len(self.rivals) < MAX_RIVALS:
                self.rivals[epoch] = r
        return r

    # ------------------------------------------------------------------------------------ frames
    def check(self, cmd: P.CommandFrame, bridge_epoch: int, newest_seq: int) -> str | None:
        """None to accept `cmd`; else the refusal reason (one of protocol.AUTHORITY_REASONS), counted.

        `newest_seq`: the seq of the newest sensor frame the bridge sampled (published or dropped).
        """
        with self._lock:
            reason = None
            if cmd.epoch != self.bound:
                reason = "no_commander" if self.bound is None else "epoch"
                r = self._rival(cmd.epoch)
                if cmd.epoch in self.rivals:
                    r.frames += 1
                    r.last_seen = time.time()
                else:
                    self.other_rival_frames += 1
            elif cmd.sensor_epoch != bridge_epoch:
                reason = "sensor_epoch"
            elif not newest_seq - self.answers_window <= cmd.answers <= newest_seq:
                reason = "answers"
            if reason is not None:
                self.refused[reason] += 1
            return reason

    def status(self) -> dict[str, object]:
        """For the bridge's status: who is bound, the rivals, the refusals by reason."""
        with self._lock:
            return {
                "bound": None if self.bound is None else f"{self.bound:08x}",
                "bound_since_unix": self.bound_since,
                "binds": self.binds,
                "unbinds": self.unbinds,
                "contended": self.bound is None and len(self.tokens) > 1,
                "engine_tokens": sorted(f"{e:08x}" for e in self.tokens),
                "rivals": [r.as_dict() for r in self.rivals.values()],
                "other_rival_frames": self.other_rival_frames,
                "refused": dict(self.refused),
                "answers_window": self.answers_window,
            }
