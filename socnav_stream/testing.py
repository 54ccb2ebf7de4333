"""Test helpers: wait on conditions, a settable clock, an in-memory sink and in-memory sources.

In the spirit of bytewax's `testing` module: small, public and documented, so tests of the
Zenoh-free cores need no bus and no sleeps, and tests of the services wait on what they expect::

    from socnav_stream.testing import Clock, CollectingSink, samples_from_trajectory, wait_until

    sink = CollectingSink()
    core = Aggregator(tmp_path, sink)                      # any core that takes `publish(key, payload)`
    for key, payload, t in samples_from_trajectory(example_trajectory(), "fleetA", "r1"):
        core.handle_sample(key, payload, rx=t)
    (closed,) = sink.decoded(EpisodeClosed, keys.ALL_CLOSED)

    sink.wait_for(lambda s: s.count(keys.ALL_SCORES) == 2)  # live services: wait, never sleep

May import layers 0-3 of the package (see docs/ARCHITECTURE.md), never the CLI; it imports no Zenoh itself
(`MemorySession` stands in for the slice of a session the producer SDK uses).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel

from socnav_stream.bus import keyexpr
from socnav_stream.errors import BusError
from socnav_stream.spec.trajectory import Trajectory
from socnav_stream.wire.codec import decode

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)
Sample = tuple[str, bytes, float]  # (key, payload, t): t is the sample's own timestamp (seconds)

__all__ = [
    "Clock",
    "CollectingSink",
    "MemorySession",
    "TrajectoryStore",
    "key_matches",
    "samples_from_trajectory",
    "wait_until",
]


def wait_until(predicate: Callable[[], T], timeout: float = 10.0, interval: float = 0.02,
               message: str | Callable[[], str] | None = None) -> T:
    """Poll `predicate` until it returns a truthy value, and return that value.

    predicate: called without arguments, on the caller's thread, every `interval` seconds.
    timeout: seconds to wait before giving up (generous: tests run on loaded 2-core machines).
    interval: seconds between polls.
    message: what was awaited (or a callable giving it, evaluated only on failure), for the error.
    Raises AssertionError naming `message`, the timeout and the last value on timeout.
    """
    deadline = time.monotonic() + timeout
    value = predicate()
    while not value:
        if time.monotonic() >= deadline:
            what = message() if callable(message) else message
            what = what or getattr(predicate, "__name__", "condition")
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; last value: {value!r}")
        time.sleep(interval)
        value = predicate()
    return value


class Clock:
    """A settable clock for the cores: a monotonic and a wall reading that only move when told.

    start: initial monotonic reading (seconds).
    wall: initial wall reading (seconds since the epoch); default 1.7e9 (a plausible present).
    Calling the clock returns the wall time, so it can stand in for `time.time` (e.g. `Producer(clock=...)`).
    """

    def __init__(self, start: float = 0.0, wall: float = 1.7e9) -> None:
        self._mono = float(start)
        self._wall = float(wall)
        self._lock = threading.Lock()

    def monotonic(self) -> float:
        """The monotonic reading, in seconds (stand-in for `time.monotonic`)."""
        return self._mono

    def time(self) -> float:
        """The wall reading, in seconds since the epoch (stand-in for `time.time`)."""
        return self._wall

    def time_ns(self) -> int:
        """The wall reading in integer nanoseconds (stand-in for `time.time_ns`)."""
        return round(self._wall * 1e9)

    def __call__(self) -> float:
        return self._wall

    def advance(self, seconds: float) -> float:
        """Move both readings forward by `seconds` (must be >= 0); return the new monotonic reading."""
        if seconds < 0:
            raise ValueError(f"a clock does not go backwards (advance({seconds}))")
        with self._lock:
            self._mono += seconds
            self._wall += seconds
            return self._mono

    def set(self, monotonic: float) -> float:
        """Move to monotonic reading `monotonic` (not backwards); the wall reading moves by the same amount."""
        return self.advance(monotonic - self._mono)


def key_matches(pattern: str, key: str) -> bool:
    """Whether `key` matches the Zenoh key expression `pattern` (Zenoh's own rules, via `bus.keyexpr`).

    pattern: e.g. `keys.ALL_CLOSED`; "*" matches one chunk, "**" any number of chunks, "$*" part of a chunk.
    key: a concrete key such as "socnav/fleetA/r1/episodes/e1/closed" (an invalid key matches nothing).
    """
    try:
        return keyexpr.includes(pattern, key)
    except BusError:
        if keyexpr.check(pattern):  # a bad pattern is the caller's mistake: raise; a bad key just does not match
            return False
        raise


class CollectingSink:
    """A `publish(key, payload)` callable that keeps everything published, in order, thread-safely.

    Give it to a core as its `publish`, or to a Zenoh subscriber as callback (`sink.on_sample`).
    """

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        self.publish(key, payload)

    def publish(self, key: str, payload: bytes) -> None:
        """Record one message.

        key: the key it was published on.
        payload: its bytes (copied with `bytes()`, so buffers may be reused by the caller).
        """
        with self._cond:
            self.items.append((str(key), bytes(payload)))
            self._cond.notify_all()

    def on_sample(self, sample: Any) -> None:
        """Zenoh subscriber callback: record `sample.key_expr` and `sample.payload`."""
        self.publish(str(sample.key_expr), sample.payload.to_bytes())

    def by_key(self, pattern: str | None = None) -> list[tuple[str, bytes]]:
        """The (key, payload) pairs whose key matches `pattern` (see `key_matches`), in arrival order.

        pattern: a key expression; None selects everything (note that Zenoh's "**" does not match
            verbatim chunks such as "@svc": `socnav/**` misses `socnav/@svc/...`).
        """
        with self._cond:
            items = list(self.items)
        return items if pattern is None else [(k, p) for k, p in items if key_matches(pattern, k)]

    def payloads(self, pattern: str | None = None) -> list[bytes]:
        """The payloads whose key matches `pattern` (None: all), in arrival order."""
        return [p for _, p in self.by_key(pattern)]

    def count(self, pattern: str | None = None) -> int:
        """How many messages have a key matching `pattern` (None: all)."""
        return len(self.by_key(pattern))

    def decoded(self, model: type[M], pattern: str | None = None, max_bytes: int = 1 << 30) -> list[M]:
        """The messages on keys matching `pattern`, decoded strictly as `model` (raises `Rejection` if one is not).

        model: the wire message class, e.g. `EpisodeClosed`.
        pattern: key expression selecting the messages (None: all).
        max_bytes: decoding size limit (large by default: announcements carry whole trajectories).
        """
        return [decode(model, p, max_bytes) for p in self.payloads(pattern)]

    def json(self, pattern: str | None = None) -> list[Any]:
        """The payloads on keys matching `pattern` (None: all), parsed as plain JSON."""
        return [json.loads(p) for p in self.payloads(pattern)]

    def wait_for(self, predicate: Callable[[CollectingSink], T], timeout: float = 10.0,
                 message: str | None = None) -> T:
        """Block until `predicate(self)` is truthy (re-checked on every publish) and return its value.

        predicate: called with this sink, e.g. `lambda s: s.count(keys.ALL_SCORES) >= 2`.
        timeout: seconds before giving up with an AssertionError that names `message`.
        message: what was awaited, for the error.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                value = predicate(self)
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    what = message or getattr(predicate, "__name__", "condition")
                    keys = sorted({k for k, _ in self.items})[:10]
                    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; last value: "
                                         f"{value!r}; {len(self.items)} message(s) on keys {keys}")
                self._cond.wait(min(left, 0.1))  # also re-check now and then (predicates may read other state)

    def clear(self) -> None:
        """Forget everything collected so far."""
        with self._cond:
            self.items.clear()

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self) -> Iterator[tuple[str, bytes]]:
        return iter(list(self.items))


class _MemoryPublisher:
    def __init__(self, session: MemorySession, key: str) -> None:
        self.session, self.key = session, key

    def put(self, payload: bytes, **_: Any) -> None:
        self.session.sink.publish(self.key, payload)

    def undeclare(self) -> None:
        pass


class _Declared:
    def undeclare(self) -> None:
        pass


class MemorySession:
    """The slice of a Zenoh session the producer SDK uses, in memory: every `put` lands in `sink`.

    Lets `Producer` and `replay_trajectory` produce the exact bytes a robot would send, with no bus.
    sink: where published samples go (default: a new `CollectingSink`).
    """

    def __init__(self, sink: CollectingSink | None = None) -> None:
        self.sink = sink if sink is not None else CollectingSink()

    def declare_publisher(self, key_expr: str, **_: Any) -> _MemoryPublisher:
        """A publisher on `key_expr` whose puts are recorded in `sink`."""
        return _MemoryPublisher(self, str(key_expr))

    def declare_queryable(self, key_expr: str, handler: Any = None, **_: Any) -> _Declared:
        """Accepted and ignored (nobody queries an in-memory session)."""
        return _Declared()

    def put(self, key_expr: str, payload: bytes, **_: Any) -> None:
        """Record one message, like `session.put`."""
        self.sink.publish(str(key_expr), payload)

    def liveliness(self) -> MemorySession:
        return self

    def declare_token(self, key_expr: str) -> _Declared:
        """Accepted and ignored (a liveliness token)."""
        return _Declared()


def samples_from_trajectory(trajectory: Trajectory | Mapping[str, Any] | str | Path, fleet: str = "fleetA",
                            robot: str = "r1", *, episode: str | None = None, context: str | None = None,
                            task_id: str = "replay", t_offset: float = 0.0) -> list[Sample]:
    """The samples a robot replaying `trajectory` would publish, as (key, payload, t) tuples, in order.

    Uses the real producer SDK and `replay_trajectory` (same encoding, sequence numbers, task changes),
    over a `MemorySession`: environment, task, episode start, then humans/objects/robot per frame, end.
    trajectory: a `Trajectory`, a SocNav trajectory dict (e.g. `sim.example_trajectory()`) or a file path.
    fleet, robot: the ids in the keys.
    episode: episode id sent with the start control (None lets the aggregator choose).
    context: context description for the task (default: the trajectory's own).
    task_id: task id of the task messages.
    t_offset: seconds added to every timestamp (e.g. to send the same file twice as two episodes).
    `t` is the sample's own timestamp; feed it as receive time to a core (`handle_sample(key, payload, rx=t)`).
    """
    from socnav_stream.producer.producer import Producer
    from socnav_stream.producer.replay import replay_trajectory
    from socnav_stream.spec.reading import read_trajectory

    traj = trajectory if isinstance(trajectory, Trajectory) else read_trajectory(
        dict(trajectory) if isinstance(trajectory, Mapping) else trajectory)
    session = MemorySession()
    producer = Producer(session, fleet, robot)
    try:
        replay_trajectory(producer, traj, rate=None, task_id=task_id, episode=episode, context=context,
                          t_offset=t_offset)
    finally:
        producer.close()
    return [(k, p, float(json.loads(p)["t"])) for k, p in session.sink.items]


class TrajectoryStore:
    """An in-memory `fetch(fleet, robot, episode) -> trajectory JSON bytes | None` for the worker core.

    trajectories: initial {(fleet, robot, episode): trajectory dict or JSON bytes}.
    `calls` lists every fetch made, so tests can assert what was (not) fetched.
    """

    def __init__(self, trajectories: Mapping[tuple[str, str, str], Mapping[str, Any] | bytes] | None = None) -> None:
        self._data: dict[tuple[str, str, str], bytes] = {}
        self.calls: list[tuple[str, str, str]] = []
        for (f, r, e), traj in (trajectories or {}).items():
            self.add(f, r, e, traj)

    def add(self, fleet: str, robot: str, episode: str, trajectory: Mapping[str, Any] | bytes) -> None:
        """Make `trajectory` (a dict, or JSON bytes) fetchable as (fleet, robot, episode)."""
        self._data[(fleet, robot, episode)] = (trajectory if isinstance(trajectory, bytes)
                                               else json.dumps(trajectory).encode())

    def __call__(self, fleet: str, robot: str, episode: str) -> bytes | None:
        self.calls.append((fleet, robot, episode))
        return self._data.get((fleet, robot, episode))
