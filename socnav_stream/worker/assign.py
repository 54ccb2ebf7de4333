"""Which worker scores which episode, with no coordinator (Zenoh-free).

* `Rendezvous` (default): highest-random-weight hashing over the live workers (their liveliness tokens).
  Every worker sees the same tokens, so every worker computes the same owner for an episode. When a worker
  dies, only its episodes move (to the owner among the rest); when one joins, it takes only the episodes
  that now hash to it. A worker that has just joined is not yet known to the others, so for `join_grace`
  seconds it holds the episodes it owns and drops those another worker scored meanwhile.
* `StaticShard` (``--shard K/N``): worker K of N takes the episodes with crc32("fleet/robot/episode") % N
  == K; no failover.
"""

from __future__ import annotations

import hashlib
import time
import zlib
from collections.abc import Callable, Iterable

from socnav_stream.errors import SocnavError


def _weight(member: str, item: str) -> int:
    return int.from_bytes(hashlib.blake2b(f"{member}\0{item}".encode(), digest_size=8).digest(), "big")


def rendezvous_owner(members: Iterable[str], fleet: str, robot: str, episode: str) -> str | None:
    """The member with the highest weight for the episode (ties broken by name), or None if no members."""
    item = f"{fleet}/{robot}/{episode}"
    return max(members, key=lambda m: (_weight(m, item), m), default=None)


def in_shard(fleet: str, robot: str, episode: str, shard: tuple[int, int]) -> bool:
    """Whether the episode belongs to static shard `shard` = (K, N)."""
    k, n = shard
    return n <= 1 or zlib.crc32(f"{fleet}/{robot}/{episode}".encode()) % n == k


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` → (K, N), with 0 <= K < N; `SocnavError` otherwise."""
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise SocnavError(f"shard {text!r} must look like K/N, e.g. 0/2") from None
    if n < 1 or not 0 <= k < n:
        raise SocnavError(f"shard {text!r}: need 0 <= K < N")
    return k, n


class Rendezvous:
    """Live workers (from liveliness) and the owner of each episode among them.

    me: this worker's id (always a member).
    join_grace: seconds after start during which the others may not know this worker yet.
    clock: monotonic clock (seconds).
    """

    failover = True

    def __init__(self, me: str, *, join_grace: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.me = me
        self.clock = clock
        self.members: set[str] = {me}
        self.settles_at = clock() + join_grace

    def alive(self, ident: str) -> bool:
        """A worker's token appeared; True if it is new."""
        new = ident not in self.members
        self.members.add(ident)
        return new

    def lost(self, ident: str) -> bool:
        """A worker's token disappeared (never removes this worker); True if it was a member."""
        if ident == self.me or ident not in self.members:
            return False
        self.members.discard(ident)
        return True

    def owner(self, fleet: str, robot: str, episode: str) -> str:
        """The live worker that scores this episode."""
        return rendezvous_owner(self.members, fleet, robot, episode) or self.me

    def settled(self) -> bool:
        """Whether the join grace is over (the others know this worker by now)."""
        return self.clock() >= self.settles_at

    def describe(self) -> str:
        return f"rendezvous/{len(self.members)}"


class StaticShard:
    """Static shard K of N: owner is this worker or a placeholder "shard-J" for the others."""

    failover = False

    def __init__(self, me: str, shard: tuple[int, int]) -> None:
        self.me = me
        self.shard = shard

    def alive(self, ident: str) -> bool:
        return False

    def lost(self, ident: str) -> bool:
        return False

    def owner(self, fleet: str, robot: str, episode: str) -> str:
        k, n = self.shard
        j = zlib.crc32(f"{fleet}/{robot}/{episode}".encode()) % n if n > 1 else k
        return self.me if j == k else f"shard-{j}"

    def settled(self) -> bool:
        return True

    def describe(self) -> str:
        return f"{self.shard[0]}/{self.shard[1]}"


Assignment = Rendezvous | StaticShard
