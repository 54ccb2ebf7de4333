"""The aggregator's logic, free of Zenoh and threads: decoded samples in, archive files and messages out.

Driven by `handle_sample` (every received producer sample, in processing order), `record_score`,
`robot_lost`/`robot_alive`, `link_down`/`link_up` (this aggregator's own connectivity), `tick` (timeouts,
flushing, gap reports, re-announcements) and `start` (resume what a previous run left open). Everything
it sends goes through the injected `publish(key, payload)`, so a service can put it on Zenoh and tests can
collect it. The parts:

* `episodes.EpisodeMachine`: when episodes open and close;
* `accounting`: rate limits, sequence gaps (lost samples), error-record rate limits;
* `recovery`: resuming `.active` episodes on start, rebuilding announcements of unscored episodes;
* `socnav_stream.archive`: the files (the only code that knows archive paths).

Input checks before a sample touches an episode: valid ids in the key, a decodable payload, a sample
time within `Rules.time_window` of the receive clock (or a relative clock) and within what MCAP holds,
the rate limit, the memory budgets. Every refusal is an error record (rate-limited per error key and
kind, with periodic summaries) and a counter; the episode is untouched.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from socnav_stream import scene
from socnav_stream.aggregator import recovery
from socnav_stream.aggregator.accounting import (
    LOST_SCHEMA,
    LOST_SCHEMA_NAME,
    LOST_TOPIC,
    ErrorLimiter,
    RateLimiter,
    StreamSeq,
    lost_record,
)
from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules
from socnav_stream.aggregator.episodes import EpisodeMachine, OpenEpisode, RobotState, cost, ns
from socnav_stream.aggregator.provisional import DEFAULT_INTERVAL, ProvisionalFeed
from socnav_stream.archive import EpisodeRef, EpisodeWriter, Layout, ScoreStore
from socnav_stream.errors import ArchiveError, InvalidId
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, decode, decode_stream, encode
from socnav_stream.wire.keys import check_id
from socnav_stream.wire.messages import (
    STREAM_MODELS,
    ArchivePaths,
    EpisodeClosed,
    ErrorRecord,
    ScoreResult,
)

log = logging.getLogger("socnav.aggregator")
Publish = Callable[[str, bytes], Any]
RELATIVE_CLOCK = 1e9
"""Sample times below this (about 2001-09-09 as epoch seconds) are a relative clock (simulation, replay)."""
MCAP_MAX_T = (2**64 - 1) / 1e9
COUNTERS = ("samples", "rejected", "late", "outside_episode", "lost", "episodes_closed", "episodes_rejected",
            "episodes_resumed", "seq_state_failed", "throttled", "queue_dropped", "scores_recorded", "scores_refused",
            "duplicates",
            "recovered_samples", "clock_jumps", "time_rejected", "budget_rejected", "rejected_bytes_dropped",
            "robots_evicted", "robots_refused", "errors_suppressed", "announced", "reannounced")
HISTORY_GUARD = 120.0
"""For this many s after start, samples of robots without an open episode that are not newer than their
last archived frame are dropped as duplicates (the producers' caches replay up to 30 s of history)."""
RESUME_GRACE = 10.0
"""Seconds after a restart (episodes resumed, or closed within HISTORY_GUARD) before idle timeouts count:
the subscription's history query (Zenoh's query timeout, 10 s) may hold back every producer's samples
until it completes, and recovered backlogs replay."""
SWEEP_INTERVAL = 0.2
"""Seconds (processing position) between sweeps over all robots: timeouts, gaps, eviction, re-announcing."""
_CLOSED_INDEX = 100_000
_MAX_PENDING = 100_000
_REANNOUNCE_PER_TICK = 50
_BULK = frozenset(("robot", "humans", "objects"))  # the high-rate streams; the others are control
_KEY_CACHE = 100_000  # producer keys remembered with their checked ids (cleared when full)
_ROBOT_COST = cost("robot", None, b"")  # estimated bytes held per robot sample (`episodes.cost`)


Closer = Callable[[Callable[[], None]], Any]
"""Runs phase B of a close (`closer(job)`): `inline` here, a bounded worker thread in the service."""


def inline(job: Callable[[], None]) -> None:
    """The default `closer`: phase B of a close runs at once, on the caller's thread."""
    job()


def dump_json(value: Any) -> bytes:
    """Compact JSON bytes of a trajectory dict (msgspec, ~10x the stdlib; the stdlib for what msgspec refuses,
    e.g. ints beyond 64 bits). Its numbers are finite: every sample was validated (msgspec writes NaN as null)."""
    try:
        return msgspec.json.encode(value)
    except (TypeError, OverflowError, msgspec.EncodeError):
        return json.dumps(value, allow_nan=False, separators=(",", ":")).encode()


@dataclass
class _Pending:
    """A closed episode announced but not yet scored: re-announced with exponential backoff."""

    ref: EpisodeRef
    message: EpisodeClosed | None  # None: rebuilt from the archive when due
    due: float
    delay: float


class Aggregator:
    """The aggregator core.

    archive_root: the archive directory (or a `socnav_stream.archive.Layout`).
    publish: `publish(key, payload)` for announcements, error records and summaries.
    rules: episode rules and budgets (`assembly.Rules`).
    source: this aggregator's id, written into records and archives.
    clock: an object with `monotonic()`, `time()` and `time_ns()` (default the `time` module; tests pass
        `socnav_stream.testing.Clock`).
    on_closed: optional hook called with every `EpisodeClosed`.
    catalogue: optional `catalogue.sink.CatalogueSink` (or any object with `closed(msg)`, `announced(fleet,
        robot, episode)` and `score(result)`): every closed episode, (re-)announcement and recorded score
        is written into it; it never raises and never blocks (the catalogue can be rebuilt from the files).
    provisional_interval: seconds of episode time between the open episodes' frame deltas for provisional
        scores (`aggregator.provisional`; 0: none).
    closer: runs phase B of every close (scene messages, MCAP summary, `.active` -> `.mcap`) given as a
        no-argument callable; default `inline` (at once). A service passes a bounded worker thread and drains
        it before exit; the core itself starts no thread.
    """

    def __init__(self, archive_root: str | os.PathLike[str] | Layout, publish: Publish, *,
                 rules: Rules | None = None, source: str = "aggregator", clock: Any = time,
                 on_closed: Callable[[EpisodeClosed], None] | None = None, catalogue: Any = None,
                 provisional_interval: float = DEFAULT_INTERVAL, closer: Closer = inline) -> None:
        self.rules = rules or Rules()
        self.closer = closer
        self.layout = archive_root if isinstance(archive_root, Layout) else Layout(
            Path(archive_root), max_open_files=max(1, self.rules.max_open_writers))
        self.root = Path(self.layout.root)
        self.publish = publish
        self.source = source
        self.clock = clock
        self.on_closed = on_closed
        self.catalogue = catalogue
        self.scores = ScoreStore(self.layout)
        self.robots: OrderedDict[tuple[str, str], RobotState] = OrderedDict()  # least recently active first
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.counters["finish_failed"] = 0  # phase B failures (the committed journals wait for the next start)
        self.machine = EpisodeMachine(self)
        self.errors = ErrorLimiter(self.rules.error_burst, self.rules.error_rate, self.rules.error_summary)
        self.closed_index: OrderedDict[tuple[str, str, str], EpisodeRef] = OrderedDict()
        self.pending: dict[tuple[str, str, str], _Pending] = {}
        self.position = float("-inf")  # receive time (monotonic) of the newest item processed
        self.memory = 0  # estimated bytes held by all open episodes and buffers
        self._writers: dict[int, OpenEpisode] = {}  # open episodes (their writers bound descriptors themselves)
        self._seq = 0
        self._last_sweep = float("-inf")
        self._archived_until: dict[tuple[str, str], float] = {}  # see start(): no episode archived twice
        self._guard_until = float("-inf")
        self._restarted = False  # `start` found a previous run's episodes (see `listening`)
        self._keys: dict[str, tuple[str, str, str, tuple[str, str]]] = {}  # see handle_sample
        self.provisional = ProvisionalFeed(publish, provisional_interval, source, clock.time)

    # ------------------------------------------------------------------ errors

    def reject(self, fleet: str | None, robot: str | None, key: str, kind: str, reason: str, fld: str = "",
               sample_t: float | None = None) -> None:
        """Count a refusal and publish its error record (unless rate-limited; then it is summarised)."""
        self.counters["rejected"] += 1
        target = keys.errors(fleet, robot) if fleet and robot else keys.SERVICE_ERRORS
        if not self.errors.allow(target, kind, self.clock.monotonic()):
            self.counters["errors_suppressed"] += 1
            return
        rec = ErrorRecord(fleet=fleet, robot=robot, key=key, kind=kind, field=fld,  # type: ignore[arg-type]
                          reason=reason, sample_t=sample_t, received_at=self.clock.time(), source=self.source)
        log.warning("rejected: robot=%s/%s key=%s field=%s kind=%s reason=%s", fleet, robot, key, fld or "-",
                    kind, reason)
        self.publish(target, encode(rec))

    def count(self, name: str, n: int = 1) -> None:
        """Add `n` to counter `name`."""
        self.counters[name] = self.counters.get(name, 0) + n

    def _summaries(self, now: float, force: bool = False) -> None:
        for target, kinds in self.errors.due_summaries(now, force):
            parts = target.split("/")
            fleet, robot = (parts[1], parts[2]) if target != keys.SERVICE_ERRORS else (None, None)
            total = sum(kinds.values())
            detail = ", ".join(f"{k} {n}" for k, n in sorted(kinds.items()))
            rec = ErrorRecord(fleet=fleet, robot=robot, key=target, kind="suppressed",
                              reason=f"{total} error record(s) suppressed by the rate limit ({detail})",
                              received_at=self.clock.time(), source=self.source)
            self.publish(target, encode(rec))

    # ------------------------------------------------------------------ input

    def handle_sample(self, key: str, payload: bytes, rx: float | None = None, rx_ns: int | None = None,
                      latched: bool = False) -> None:
        """One received producer sample. Never raises for bad input: it is rejected with an error record.

        key: the key it arrived on; payload: its bytes; rx: receive time (monotonic s); rx_ns: receive
        wall time (ns); latched: an env/task value fetched from a producer's queryable (late join): it
        updates the robot's state but opens nothing and is not sequence-checked.
        """
        rx = self.clock.monotonic() if rx is None else rx
        rx_ns = self.clock.time_ns() if rx_ns is None else rx_ns
        if rx > self.position:
            self.position = rx
        ids = self._keys.get(key)  # (fleet, robot, stream, (fleet, robot)) of a key whose ids were checked before
        if ids is None:
            parsed = keys.parse(key)
            if parsed is None or parsed.kind not in STREAM_MODELS:
                return  # not a producer stream (announcements, scores, errors, other services)
            try:
                fleet, robot = check_id(parsed.fleet, "fleet"), check_id(parsed.robot, "robot")
            except InvalidId as exc:
                self.reject(None, None, key, "bad-key", str(exc), "key")
                return
            if len(self._keys) >= _KEY_CACHE:
                self._keys.clear()
            self._keys[key] = ids = (fleet, robot, parsed.kind, (fleet, robot))
        fleet, robot, stream, robot_key = ids
        state = self.robots.get(robot_key)
        if state is not None:  # `_state` for a known robot, inlined
            self.robots.move_to_end(robot_key)
            state.last_rx = rx
        else:
            state = self._state(fleet, robot, key, rx)
            if state is None:
                return
        if latched:
            allowed = True
        elif stream in _BULK:
            allowed = state.rate.allow(rx)
        else:  # control streams have their own limiter: a flood of samples never throttles a start or an end
            if state.control_rate is None:
                state.control_rate = RateLimiter(self.rules.control_rate_limit, self.rules.rate_burst)
            allowed = state.control_rate.allow(rx)
        try:
            msg = decode_stream(stream, payload, self.rules.max_message_bytes)
        except Rejection as rej:
            if not allowed:
                self._throttled(state, key, stream, rx)
                return
            self.reject(fleet, robot, key, rej.kind, rej.reason, rej.field)
            self._archive_rejected(state, key, payload, rej.reason, rej.field, rej.kind, rx_ns)
            return
        t = msg.t
        if not (0.0 <= t < RELATIVE_CLOCK or  # what `_time_problem` accepts, checked inline first
                (0.0 <= t <= MCAP_MAX_T and abs(t - rx_ns / 1e9) <= self.rules.time_window)):
            why = self._time_problem(t, rx_ns)
            if why is not None:
                self.counters["time_rejected"] += 1
                self.reject(fleet, robot, key, "clock", why, "t", t)
                return
        if self._archived_until and state.episode is None and not latched and \
                msg.t <= self._archived_until.get((fleet, robot), float("-inf")):
            self.counters["duplicates"] += 1  # history replayed by a producer's cache: already archived
            return
        # the sequence number is accounted before this aggregator's own refusals (rate, budget), so what it
        # refuses is reported as refused (`rejected_samples`), never as a gap lost in transit
        seq = getattr(msg, "seq", None)
        if seq is not None and not latched:
            tracker = state.seq.get(stream)
            if tracker is not None and tracker.last is not None and seq == tracker.last + 1:
                tracker.last = seq  # the next one in order: `StreamSeq.see`'s common case, inlined
                if t > tracker.last_t:
                    tracker.last_t = t
            elif not self._sequence(state, stream, seq, rx, t):
                return
        if not allowed:
            self._throttled(state, key, stream, rx)
            return
        if not latched and stream in _BULK:
            ep = state.episode
            if ep is not None:
                r = self.rules  # `_within_budget`'s common case inlined: a robot sample within every budget
                fits = (stream == "robot" and ep.memory + _ROBOT_COST <= r.max_episode_memory and
                        state.pre_memory + ep.memory + _ROBOT_COST <= r.max_robot_memory and
                        self.memory + _ROBOT_COST <= r.max_total_memory)
                if not fits and not self._within_budget(state, stream, msg, payload, key):
                    ep.builder.rejected += 1
                    return
        self.counters["samples"] += 1
        if latched:
            if stream == "env":
                state.env = (msg, payload, rx_ns)
            elif stream == "task" and state.episode is None:
                state.task = (msg, payload, rx_ns)
            return
        try:
            self.machine.dispatch(state, stream, msg, payload, rx, rx_ns)
        except (OSError, ArchiveError) as exc:  # the archive disk: report, keep serving the other robots
            self.reject(fleet, robot, key, "internal", f"archive write failed: {exc}")
        ep = state.episode
        if ep is not None:
            self._writers[id(ep)] = ep  # `_touch`, inlined

    def _throttled(self, state: RobotState, key: str, stream: str, rx: float) -> None:
        """A sample over the robot's rate limit: counted (`throttled`, the episode's `rejected_samples`), and
        reported at most once per second per robot."""
        self.counters["throttled"] += 1
        if state.episode is not None:
            state.episode.builder.rejected += 1
        if rx - state.last_rate_report >= 1.0:
            state.last_rate_report = rx
            limit = self.rules.rate_limit if stream in _BULK else self.rules.control_rate_limit
            dropped = state.rate.dropped + (state.control_rate.dropped if state.control_rate else 0)
            self.reject(state.fleet, state.robot, key, "rate-limit", f"more than {limit:g} {stream} samples/s"
                        f"{'' if stream in _BULK else ' (control)'}; {dropped} dropped so far")

    def account(self, delta: int) -> None:
        """Add `delta` estimated bytes to the aggregator-wide memory in use."""
        self.memory += delta

    def _state(self, fleet: str, robot: str, key: str, rx: float) -> RobotState | None:
        state = self.robots.get((fleet, robot))
        if state is not None:
            self.robots.move_to_end((fleet, robot))
            state.last_rx = rx
            return state
        if len(self.robots) >= self.rules.max_robots:
            self._evict(rx, need=1)
            if len(self.robots) >= self.rules.max_robots:
                self.counters["robots_refused"] += 1
                self.reject(fleet, robot, key, "budget", f"{len(self.robots)} robots tracked (max_robots "
                            f"{self.rules.max_robots}, every one with an open episode); sample refused", "key")
                return None
        state = self.robots[(fleet, robot)] = RobotState(fleet, robot, self._limiter(), last_rx=rx)
        return state

    def _evict(self, now: float, need: int = 0) -> None:
        """Forget robots without an open episode: idle ones always, the least recently active if `need`."""
        for k in list(self.robots):
            st = self.robots[k]
            if st.episode is not None:
                continue
            if now - st.last_rx >= self.rules.robot_evict_after or need > 0:
                self.account(-st.pre_memory)
                del self.robots[k]
                self.counters["robots_evicted"] += 1
                need -= 1
            elif need <= 0:
                break  # ordered by activity: the rest are more recent

    def _time_problem(self, t: float, rx_ns: int) -> str | None:
        """Why sample time `t` is refused, or None (see `Rules.time_window`)."""
        if 0.0 <= t < RELATIVE_CLOCK:
            return None
        now = rx_ns / 1e9
        w = self.rules.time_window
        if t < 0.0 or t > MCAP_MAX_T or abs(t - now) > w:
            return (f"t={t!r} is outside the accepted window: within {w:g} s of the receive clock ({now:.0f}) "
                    f"or a relative clock 0 <= t < {RELATIVE_CLOCK:g}; MCAP holds 0..{MCAP_MAX_T:.4g} s")
        return None

    def _within_budget(self, state: RobotState, stream: str, msg: Any, payload: bytes, key: str) -> bool:
        ep = state.episode
        if ep is None:
            return True  # the pre-episode buffer is bounded on its own
        c = cost(stream, msg, payload)
        r = self.rules
        which = None
        if ep.memory + c > r.max_episode_memory:
            which = f"the episode's memory budget ({r.max_episode_memory} bytes, max_episode_memory)"
        elif state.memory + c > r.max_robot_memory:
            which = f"the robot's memory budget ({r.max_robot_memory} bytes, max_robot_memory)"
        elif self.memory + c > r.max_total_memory:
            which = f"the aggregator's memory budget ({r.max_total_memory} bytes, max_total_memory)"
        if which is None:
            return True
        self.counters["budget_rejected"] += 1
        self.reject(state.fleet, state.robot, key, "budget", f"{stream} sample (~{c} bytes held) exceeds {which}; "
                    f"not used, the episode is kept", "", msg.t)
        return False

    def _archive_rejected(self, state: RobotState, key: str, payload: bytes, reason: str, fld: str, kind: str,
                          rx_ns: int) -> None:
        ep = state.episode
        if ep is None or kind == "oversize":
            return
        ep.builder.rejected += 1
        try:  # raw bytes while the episode's budget (max_rejected_bytes) lasts, then only the reason
            if not ep.writer.add_rejected(key, payload, reason, fld, kind, rx_ns):
                self.counters["rejected_bytes_dropped"] += len(payload)
        except (OSError, ArchiveError) as exc:
            log.warning("archive write failed: %s", exc)

    def _sequence(self, state: RobotState, stream: str, seq: int, rx: float, t: float) -> bool:
        """Account for a producer sequence number; False for a duplicate (dropped, counted)."""
        tracker = state.seq.get(stream)
        if tracker is None:  # seen from its producer's start: every sample before the first one here is missing
            tracker = state.seq[stream] = StreamSeq(last=-1) if state.from_start else StreamSeq()
        verdict = tracker.see(seq, rx, t)
        if verdict.kind == "duplicate":
            self.counters["duplicates"] += 1
            return False
        if verdict.kind == "filled":
            self.counters["recovered_samples"] += 1
        return True

    def _expire_gaps(self, now: float, states: list[RobotState] | None = None, why: str = "",
                     into: OpenEpisode | None = None) -> None:
        """Report gaps older than `gap_window` at `now` (all of them with now=inf) as lost."""
        for state in self.robots.values() if states is None else states:
            for stream, tracker in state.seq.items():
                if not tracker.gaps:
                    continue
                gap = tracker.expire(now, self.rules.gap_window)
                if not gap:
                    continue
                state.lost += gap
                self.counters["lost"] += gap
                ep = into or state.episode
                if ep is not None:
                    ep.builder.lost += gap
                    ep.lost_streams[stream] = ep.lost_streams.get(stream, 0) + gap
                    self._journal_lost(ep, stream, gap, why or "not recovered in time")
                    if stream in ("episode", "task") and "control-gap" not in ep.flags:
                        ep.flags.append("control-gap")
                self.reject(state.fleet, state.robot, keys.stream(state.fleet, state.robot, stream), "lost",
                            f"{gap} {stream} sample(s) missing and not recovered "
                            f"{why or f'within {self.rules.gap_window:g} s'} (lost in transit or while this "
                            "aggregator was down)", "seq")

    def _journal_lost(self, ep: OpenEpisode, stream: str, gap: int, why: str) -> None:
        """Write a loss report into the episode's journal (a resumed episode keeps its lost counts)."""
        try:
            ep.writer.add_foreign(LOST_TOPIC, LOST_SCHEMA_NAME, "jsonschema", LOST_SCHEMA, "json",
                                  self.clock.time_ns(), lost_record(stream, gap, why))
        except (OSError, ArchiveError) as exc:
            log.warning("cannot journal a loss report: %s", exc)

    # ------------------------------------------------------------------ writers

    def _touch(self, ep: OpenEpisode) -> None:
        self._writers[id(ep)] = ep

    def _forget_writer(self, ep: OpenEpisode) -> None:
        self._writers.pop(id(ep), None)

    def discard(self, ep: OpenEpisode) -> None:
        """Drop an open episode and its journal without a trace (it held no robot sample)."""
        self._forget_writer(ep)
        self.account(-ep.memory)
        ep.writer.discard()

    # ------------------------------------------------------------------ open / close (Host of the machine)

    def _new_id(self) -> str:
        self._seq += 1
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(self.clock.time()))
        return f"ep-{stamp}-{os.urandom(3).hex()}-{self._seq:04d}"

    def open_episode(self, state: RobotState, rx: float, episode: str | None) -> OpenEpisode:
        """Open a new episode for `state` (archiving its latched env/task and recent humans/objects)."""
        opened_at = self.clock.time()
        ref = self.layout.claim(state.fleet, state.robot, episode or self._new_id(), opened_at)
        writer = EpisodeWriter(self.layout, ref, meta={"aggregator": self.source, "producer_episode": episode or "",
                                                     "producer_instance": state.instance or ""},
                               flush_interval=self.rules.flush_interval, opened_at=opened_at,
                               rejected_budget=self.rules.max_rejected_bytes)
        builder = EpisodeBuilder(state.fleet, state.robot, ref.episode, self.rules)
        ep = OpenEpisode(builder, writer, ref, rx)
        for stream, latched in (("env", state.env), ("task", state.task)):
            if latched is not None:
                msg, payload, rx_ns = latched
                writer.add(stream, payload, rx_ns, ns(msg.t))
                builder.add(stream, msg)
                ep.memory += cost(stream, msg, payload)
                self.account(cost(stream, msg, payload))
        for stream, msg, payload, rx_ns, when, c in state.pre:
            if rx - when <= self.rules.pre_episode:
                writer.add(stream, payload, rx_ns, ns(msg.t))
                builder.add(stream, msg)
                ep.memory += c
            else:
                self.account(-c)
        state.pre.clear()
        state.pre_memory = 0
        state.episode = ep
        self._touch(ep)
        log.info("episode opened: %s/%s %s", state.fleet, state.robot, ref.episode)
        return ep

    def finish(self, ep: OpenEpisode, reason: str) -> None:
        """Close `ep`: archive it and announce it, or, with fewer than `min_frames` frames, refuse it."""
        self._forget_writer(ep)
        self.account(-ep.memory)
        b = ep.builder
        self.provisional.forget(b.fleet, b.robot, b.episode)
        state = self.robots.get((b.fleet, b.robot))
        if state is not None:  # gaps still open now belong to this episode: nothing can fill them any more
            self._expire_gaps(float("inf"), [state], "before the episode closed", ep)
            self._save_seq(state)
        traj = b.trajectory(reason, self.source)
        frames = len(traj["sequence"])
        if frames < self.rules.min_frames:
            self._refuse_episode(ep, reason, frames)
            return
        if not traj.get("grid"):  # the dataset format requires the occupancy grid (§A.2); no scene needed
            traj["grid"] = scene.occupancy_grid(traj)
        task = b.task
        closed_at = self.clock.time()
        meta = {"reason": reason, "frames": str(frames), "late_samples": str(b.late), "lost_samples": str(b.lost),
                "rejected_samples": str(b.rejected), "closed_at": repr(closed_at),
                "task": task.model_dump_json() if task else "", "context": (task.context or "") if task else "",
                "flags": ",".join(ep.flags),
                "lost_streams": json.dumps(ep.lost_streams, sort_keys=True) if ep.lost_streams else ""}
        data = dump_json(traj)  # serialised once: JSON file, attachment, announcement
        times = b.robot_samples.times
        msg = EpisodeClosed(
            fleet=b.fleet, robot=b.robot, episode=b.episode, reason=reason,
            t_start=times[0] if times else 0.0, t_end=times[-1] if times else 0.0, frames=frames,
            samples=dict(b.counts), late_samples=b.late, rejected_samples=b.rejected, lost_samples=b.lost,
            task=task.model_dump(exclude_none=True) if task else None, context=task.context if task else None,
            context_values=list(task.context_values) if task and task.context_values else None,
            archive=ArchivePaths(mcap=str(self.layout.mcap_path(ep.ref)),
                                 trajectory=str(self.layout.trajectory_path(ep.ref))),
            aggregator=self.source, closed_at=closed_at)
        eid = (b.fleet, b.robot, b.episode)
        self._remember(ep.ref)
        self.pending[eid] = _Pending(ep.ref, msg, self.clock.monotonic() + self.rules.announce_retry,
                                     self.rules.announce_retry)
        while len(self.pending) > _MAX_PENDING:  # no worker for a long time: the next start finds the rest
            del self.pending[next(iter(self.pending))]
        # commit first (close metadata into the journal, then the trajectory JSON: the commit point), then
        # announce: a `closed` announcement always names an archived episode (a kill between the two leaves a
        # committed episode that the next start finishes and re-announces; announcing first would let a kill
        # leave an announced episode that the next start resumes as open). The rest (scene messages, MCAP
        # attachment + summary, `.active` -> `.mcap`) is phase B, handed to `closer` below.
        try:
            ep.writer.commit(data, meta)
        except BaseException:  # not archived after all: no score record may name it (the .active stays)
            self.pending.pop(eid, None)
            self.closed_index.pop(eid, None)
            raise
        head = encode(msg)
        payload = head[:-1] + b',"trajectory":' + data + b"}" if len(data) <= self.rules.inline_limit else head
        self.counters["announced"] += 1
        self.publish(keys.closed(*eid), payload)
        self.counters["episodes_closed"] += 1
        log.info("episode closed: %s/%s %s reason=%s frames=%d", b.fleet, b.robot, b.episode, reason, frames)
        if self.on_closed is not None:
            try:
                self.on_closed(msg)
            except Exception:
                log.exception("on_closed hook failed")
        counts = {"late": b.late, "lost": b.lost, "rejected": b.rejected}
        self.closer(functools.partial(self._finalize, ep.writer, traj, msg, counts))  # then the catalogue

    def _finalize(self, writer: EpisodeWriter, traj: dict[str, Any], msg: EpisodeClosed,
                  counts: dict[str, int]) -> None:
        """Phase B of a close, run by `closer` (maybe on its thread: touches only the committed writer and
        thread-safe sinks): the scene description and its Foxglove messages, `EpisodeWriter.finalize`, then
        the catalogue (closed + announced, so its row describes the final MCAP; a score recorded before
        that is kept). A failure leaves the committed journal, which the next start finishes
        (`recovery.finish_committed`)."""
        try:
            extra = scene.foxglove.messages(scene.describe(traj), reason=msg.reason, counts=counts,
                                            closed_ns=round(msg.closed_at * 1e9),
                                            relative_start_ns=round(writer.opened_at * 1e9))
            writer.finalize(extra)
        except Exception as exc:
            self.counters["finish_failed"] += 1
            log.error("cannot finish the MCAP of %s (committed; the next start finishes it): %s",
                      writer.ref.name, exc)
        if self.catalogue is not None:
            self.catalogue.closed(msg)
            self.catalogue.announced(msg.fleet, msg.robot, msg.episode)

    def _announce(self, msg: EpisodeClosed) -> None:
        self.counters["announced"] += 1
        self.publish(keys.closed(msg.fleet, msg.robot, msg.episode), encode(msg))
        if self.catalogue is not None:
            self.catalogue.announced(msg.fleet, msg.robot, msg.episode)

    def _refuse_episode(self, ep: OpenEpisode, reason: str, frames: int) -> None:
        b = ep.builder
        why = (f"episode {b.episode} closed ({reason}) with {frames} frame(s), fewer than {self.rules.min_frames}: "
               "not archived as a trajectory, not scored")
        ep.writer.discard()
        record = {"fleet": b.fleet, "robot": b.robot, "episode": b.episode, "reason": reason, "frames": frames,
                  "samples": b.counts, "why": why, "closed_at": self.clock.time(), "aggregator": self.source,
                  "lost_samples": b.lost, "lost_streams": dict(ep.lost_streams)}  # losses reported into it
        try:  # a small record instead of MCAP + JSON (a flood of `start`s costs one file each, no scoring)
            path = self.layout.rejected_path(ep.ref)
            self.layout.make_dirs(path.parent)
            self.layout.write_atomic(path, json.dumps(record).encode())
        except (OSError, ArchiveError) as exc:
            log.warning("cannot write the rejected-episode record: %s", exc)
        self.counters["episodes_rejected"] += 1
        self.reject(b.fleet, b.robot, keys.stream(b.fleet, b.robot, "episode"), "episode-rejected", why)

    def _remember(self, ref: EpisodeRef) -> None:
        self.closed_index[(ref.fleet, ref.robot, ref.episode)] = ref
        while len(self.closed_index) > _CLOSED_INDEX:
            self.closed_index.popitem(last=False)

    def producer_started(self, key: str, rx: float | None = None) -> None:
        """The first message a producer ever sent (its robot-wide order counter is 0) arrived on `key`
        (`producer_seen` with counter 0, for callers that do not know the producer's instance)."""
        self.producer_seen(key, None, 0, rx)

    def producer_seen(self, key: str, instance: bytes | None, counter: int, rx: float | None = None) -> None:
        """The first message of a producer instance that this aggregator handles (order attachment: its
        `instance` and robot-wide `counter`) arrived on `key`; call before handling it.

        Restores what the robot's sequence accounting needs when this run knows nothing of the robot:
        * the instance archived the robot's last episode (`Layout.seq_state_path`): its streams continue
          from the sequence numbers recorded then, so what it sent while no aggregator ran and its cache no
          longer holds is reported lost;
        * a message with counter 0, or another instance than the recorded one (the producer restarted
          since): nothing of this instance was archived, so its streams count from 0 and every sample
          before the first one received is reported lost (a robot whose cache is shorter than the time no
          aggregator processed it).
        Without a record (never archived here) only counter 0 says the producer is seen from its start."""
        parsed = keys.parse(key)
        if parsed is None or parsed.kind not in STREAM_MODELS:
            return
        try:
            fleet, robot = check_id(parsed.fleet, "fleet"), check_id(parsed.robot, "robot")
        except InvalidId:
            return  # rejected when the item itself is handled
        state = self._state(fleet, robot, key, self.clock.monotonic() if rx is None else rx)
        if state is None:
            return
        inst = instance.hex() if instance is not None else None
        if inst is not None and state.instance == inst:
            return
        state.instance = inst or state.instance
        if state.seq:  # known here (resumed, recently archived, or seen in this run): its trackers go on
            return
        saved = self._load_seq(fleet, robot) if inst is not None else None
        if saved is not None:
            if saved["instance"] == inst:
                for stream, (last, last_t) in saved["streams"].items():
                    state.seq[stream] = StreamSeq(last=last, last_t=last_t)
            else:  # restarted since the robot's last close: nothing of this instance was archived
                state.from_start = True
        elif counter == 0 and not self.layout.has_robot(fleet, robot):
            state.from_start = True

    def _limiter(self) -> RateLimiter:
        """A robot's sample rate limiter (`Rules.rate_limit`, bursts of `Rules.rate_burst` s)."""
        return RateLimiter(self.rules.rate_limit, self.rules.rate_burst)

    def resume_point(self, source: str, instance: bytes) -> list[int] | None:
        """Per stream (`wire.keys.STREAMS` order), how many messages of producer `instance` of `source`
        (``socnav/<fleet>/<robot>``) this archive has handled already, when it knows (an episode resumed
        from its journal, or the robot's sequence record, of the same instance); None otherwise.

        `bus.advanced.CausalOrder` then continues the producer at that point instead of settling it, so
        its live messages wait for the missing ones (the caches' history) however late those arrive. A
        producer's sequence numbers are its streams' message indices (`Producer` numbers every message)."""
        parts = source.split("/")
        if len(parts) != 3:
            return None
        inst = instance.hex()
        state = self.robots.get((parts[1], parts[2]))
        if state is not None and state.seq and state.instance is not None:
            if state.instance != inst:
                return None
            seqs = {s: t.last for s, t in state.seq.items()}
        else:
            saved = self._load_seq(parts[1], parts[2])
            if saved is None or saved["instance"] != inst:
                return None
            seqs = {s: last for s, (last, _t) in saved["streams"].items()}
        return [(last + 1) if (last := seqs.get(s)) is not None else 0 for s in keys.STREAMS]

    def _load_seq(self, fleet: str, robot: str) -> dict[str, Any] | None:
        """The robot's recorded sequence state (`_save_seq`), or None (none, unreadable or malformed)."""
        try:
            raw = json.loads(self.layout.seq_state_path(fleet, robot).read_bytes())
            streams = {str(k): (int(v[0]), float(v[1])) for k, v in raw["streams"].items()
                       if k in STREAM_MODELS}
            return {"instance": str(raw.get("instance") or ""), "streams": streams}
        except (OSError, ValueError, TypeError, KeyError, IndexError, AttributeError, InvalidId):
            return None

    def _save_seq(self, state: RobotState) -> None:
        """Record the robot's last sequence number per stream and its producer instance (at every close and
        at a stop): a later run restores them (`producer_seen`). No fsync: a lost record only means the
        next run cannot count what the robot sent while none ran."""
        if state.instance is None or not state.seq:
            return
        streams = {s: [t.last, t.last_t if t.last_t != float("-inf") else -1.0]
                   for s, t in state.seq.items() if t.last is not None}
        try:
            self.layout.write_atomic(self.layout.seq_state_path(state.fleet, state.robot),
                                     json.dumps({"instance": state.instance, "streams": streams}).encode(),
                                     fsync=False)
        except (OSError, ArchiveError, InvalidId) as exc:
            self.counters["seq_state_failed"] += 1
            log.warning("cannot record the sequence state of %s/%s: %s", state.fleet, state.robot, exc)

    def robot_lost(self, fleet: str, robot: str, now: float | None = None) -> None:
        """The robot's liveliness token went away: close its episode after `lost_grace` unless it returns."""
        state = self.robots.get((fleet, robot))
        if state is not None and state.episode is not None:
            state.lost_at = self.clock.monotonic() if now is None else now

    def robot_alive(self, fleet: str, robot: str, now: float | None = None) -> None:
        """The robot's liveliness token is (back) up. Back after a loss: its episode's idle clock restarts
        at `now` (receive clock), so what its cache recovers from the gap has time to arrive."""
        state = self.robots.get((fleet, robot))
        if state is not None:
            if state.lost_at is not None and state.episode is not None:
                ep = state.episode
                now = self.clock.monotonic() if now is None else now
                ep.last_robot_rx = max(now, ep.last_robot_rx if ep.last_robot_rx is not None else ep.opened_rx)
            state.lost_at = None

    def robot_waiting(self, fleet: str, robot: str, now: float) -> None:
        """Messages of the robot wait in the service's reorder buffer at `now` for a gap (recovery from its
        producer's cache): they are applied once it is filled, so its episode is neither idle nor lost
        before `now` (the buffer's own limits bound the wait)."""
        state = self.robots.get((fleet, robot))
        ep = state.episode if state is not None else None
        if ep is None:
            return
        if ep.last_robot_rx is None or now > ep.last_robot_rx:
            ep.last_robot_rx = now
        if state is not None and state.lost_at is not None and now > state.lost_at:
            state.lost_at = now

    def link_down(self, now: float | None = None) -> None:
        """This aggregator has no transport at all (its router is down): no idle or robot-lost close for at
        most `Rules.outage_grace` s from `now` (receive clock), while the producers' caches keep the data."""
        if self.machine.link_down_at is None:
            self.counters["link_downs"] = self.counters.get("link_downs", 0) + 1
            log.warning("no transport: idle and robot-lost timeouts suspended for at most %g s",
                        self.rules.outage_grace)
        self.machine.link_down(self.clock.monotonic() if now is None else now)

    def link_up(self, now: float | None = None) -> None:
        """A transport is back: idle clocks and robot-lost timers of open episodes restart from `now`."""
        if self.machine.link_down_at is not None:
            log.info("transport back: idle and robot-lost timers restart now")
        self.machine.link_up(iter(list(self.robots.values())), self.clock.monotonic() if now is None else now)

    def tick(self, now: float | None = None, *, timeouts: bool = True) -> None:
        """Timeouts at processing position `now` (receive clock), flushing, gap reports, re-announcements.

        now: the processing position: the current monotonic time when the input is caught up, else the
        receive time of the last item processed (so a lagging queue never closes live episodes).
        timeouts: False while the service drains its queues on a stop (nothing new can arrive: every robot
        would look idle, and a gap could still be filled by the next run from the caches): no idle,
        robot-lost or gap timeout, no eviction.
        """
        now = self.clock.monotonic() if now is None else now
        for ep in list(self._writers.values()):
            ep.writer.maybe_flush()
        if abs(now - self._last_sweep) < SWEEP_INTERVAL:
            return  # the sweeps below visit every robot: a few times a second is enough
        self._last_sweep = now
        self.provisional.sweep(ep.builder for ep in list(self._writers.values()))
        if self._archived_until and self.clock.monotonic() > self._guard_until:
            self._archived_until = {}
        if timeouts:
            self.machine.expire(iter(list(self.robots.values())), now)
            self._expire_gaps(now)
            if self.robots and len(self.robots) > self.rules.max_robots // 2:
                self._evict(now)
            elif self.robots:
                first = next(iter(self.robots.values()))
                if now - first.last_rx >= self.rules.robot_evict_after:
                    self._evict(now)
        self._summaries(self.clock.monotonic())
        self._reannounce(self.clock.monotonic())

    def shutdown(self, reason: str = "shutdown") -> None:
        """Close every open episode with `reason` (the `--close-on-exit` behaviour)."""
        for state in list(self.robots.values()):
            self.machine.close(state, reason)
        self._summaries(self.clock.monotonic(), force=True)

    def suspend(self) -> None:
        """Stop without closing: every open episode's `.active` file stays, to be resumed by the next start;
        robots between episodes get their sequence state recorded (`_save_seq`)."""
        for state in self.robots.values():
            ep = state.episode
            if ep is not None:
                ep.writer.abandon()
                state.episode = None
            elif state.instance is not None and state.seq and self.layout.has_robot(state.fleet, state.robot):
                self._save_seq(state)
        self._writers.clear()
        self._summaries(self.clock.monotonic(), force=True)

    def open_episodes(self) -> dict[str, str]:
        """`fleet/robot` → open episode id."""
        return {f"{f}/{r}": s.episode.builder.episode for (f, r), s in self.robots.items() if s.episode}

    # ------------------------------------------------------------------ start (resume, re-announce)

    def start(self, fleets: Collection[str] | None = None) -> list[str]:
        """Resume every `.active` episode left by the previous run and queue re-announcements of closed,
        unscored episodes (call after subscribing to scores). Returns the resumed episodes' names.

        fleets: only episodes of these fleets (an aggregator of `socnav/fleetA/**` sharing an archive with
        others takes only its own); None: all."""
        resumed = []
        for rebuilt in recovery.resume_all(self.layout, self.rules, self.source, self._report_resume, fleets):
            key = (rebuilt.ref.fleet, rebuilt.ref.robot)
            state = self.robots.get(key)
            if state is None:
                state = self.robots[key] = RobotState(key[0], key[1], self._limiter(),
                                                      last_rx=self.clock.monotonic())
            if state.episode is not None:  # two .active files of one robot: the older one is finished
                self.machine.close(state, "superseded")
            ep = OpenEpisode(rebuilt.builder, rebuilt.writer, rebuilt.ref, self.clock.monotonic(),
                             last_robot_rx=self.clock.monotonic(), started=rebuilt.started, resumed=True,
                             clock=rebuilt.clock, memory=rebuilt.memory,
                             lost_streams=dict(rebuilt.lost_streams))
            ep.flags.append("resumed")
            state.episode = ep
            state.env, state.task = rebuilt.env, rebuilt.task
            state.instance = rebuilt.instance or state.instance
            now = self.clock.monotonic()
            for stream, last in rebuilt.last_seq.items():  # with the gaps the previous run had not reported
                state.seq[stream] = StreamSeq.resumed(last, rebuilt.last_t.get(stream, float("-inf")),
                                                      rebuilt.holes.get(stream, ()), now)
            self.account(ep.memory)
            self._touch(ep)
            self.counters["episodes_resumed"] += 1
            resumed.append(rebuilt.ref.name)
            if rebuilt.ended is not None:  # it had ended when the previous run stopped: close it now
                self.machine.close(state, rebuilt.ended)
        now = self.clock.monotonic()
        self._archived_until = {}
        for key, end in recovery.recent_ends(self.layout, HISTORY_GUARD, self.clock.time()).items():
            if fleets is not None and key[0] not in fleets:
                continue
            self._archived_until[key] = end.t_end
            state = self.robots.get(key)
            if state is None:
                state = self.robots[key] = RobotState(key[0], key[1], self._limiter(),
                                                      last_rx=now)
            for stream, last in end.last_seq.items():  # replayed history is then a duplicate by its seq
                if stream not in state.seq:
                    state.seq[stream] = StreamSeq(last=last, last_t=end.last_t.get(stream, float("-inf")))
        self._guard_until = now + HISTORY_GUARD
        self._restarted = bool(resumed or self._archived_until)
        if self._restarted:  # a restart (not a first start): recovered backlogs replay
            self.machine.quiet_until = now + RESUME_GRACE
        for ref in recovery.unscored(self.layout, self.scores):
            if fleets is not None and ref.fleet not in fleets:
                continue
            self.pending.setdefault((ref.fleet, ref.robot, ref.episode), _Pending(ref, None, now, 0.0))
        return resumed

    def listening(self, now: float | None = None) -> None:
        """The samples are subscribed (after `start`): after a restart, idle timeouts count from
        `RESUME_GRACE` s after `now`, and an open episode without a robot sample since `now` gets
        `Rules.outage_grace` s instead of the idle timeout. Zenoh holds each stream's live samples until the
        subscription's history query of that stream is over (up to its 10 s query timeout, longer when the
        queue lags), and the recovered backlogs replay."""
        if not self._restarted:
            return
        now = self.clock.monotonic() if now is None else now
        self.machine.quiet_until = max(self.machine.quiet_until, now + RESUME_GRACE)
        self.machine.reconnected_at = max(self.machine.reconnected_at, now)

    def handled_points(self) -> dict[str, tuple[bytes, int]]:
        """Stream key (``socnav/<fleet>/<robot>/<stream>``) → (producer instance, index): the messages of
        that instance's stream below the index are handled already (archived, or reported lost) by this
        archive, from the resumed episodes and the robots' sequence records. Zenoh's history for a
        restarted aggregator replays whole caches (up to ~150,000 messages at 50 robots), nearly all of them
        handled: the service drops those on arrival instead of queueing them (`AggregatorService`).
        A stream with gaps not yet reported is handled only up to its first gap (the replay may fill it)."""
        out: dict[str, tuple[bytes, int]] = {}
        for (fleet, robot), state in list(self.robots.items()):
            streams: dict[str, int] = {}
            inst = state.instance
            if state.episode is not None and inst is not None and state.seq:
                for stream, tracker in state.seq.items():
                    if tracker.last is not None:
                        streams[stream] = min([tracker.last + 1] + [g.first for g in tracker.gaps])
            else:
                saved = self._load_seq(fleet, robot)
                if saved is None or not saved["instance"]:
                    continue
                inst = saved["instance"]
                streams = {stream: last + 1 for stream, (last, _t) in saved["streams"].items()}
            try:
                raw = bytes.fromhex(inst or "")
            except ValueError:
                continue
            if len(raw) != 8:
                continue
            for stream, point in streams.items():
                if point > 0:
                    out[keys.stream(fleet, robot, stream)] = (raw, point)
        return out

    def _report_resume(self, what: str, reason: str) -> None:
        rec = ErrorRecord(key=what, kind="internal", reason=reason, received_at=self.clock.time(), source=self.source)
        self.publish(keys.SERVICE_ERRORS, encode(rec))

    def _reannounce(self, now: float) -> None:
        """Re-announce due pending episodes. Done means a result by *any* model id: an episode scored by a
        model that a worker has since replaced is not re-announced (the worker catches up its backlog for
        the new model itself, see `worker.core`)."""
        due = [k for k, p in self.pending.items() if p.due <= now][:_REANNOUNCE_PER_TICK]
        for k in due:
            p = self.pending[k]
            if self.scores.get(p.ref):
                del self.pending[k]
                continue
            msg = p.message or recovery.announcement(self.layout, p.ref, self.source)
            if msg is None:
                del self.pending[k]
                continue
            p.message = msg
            p.delay = min(self.rules.announce_retry_max, max(self.rules.announce_retry, p.delay * 2))
            p.due = now + p.delay
            self.counters["reannounced"] += 1
            self._announce(msg)

    # ------------------------------------------------------------------ scores and queries

    def record_score(self, key: str, payload: bytes) -> bool:
        """Record a published score in the archive (idempotent): only under the key's own ids, with a valid
        model id, for an archived episode. True if the record was new."""
        parsed = keys.parse(key)
        if parsed is None or parsed.kind != "score" or parsed.episode is None:
            return False
        try:
            fleet, robot = check_id(parsed.fleet, "fleet"), check_id(parsed.robot, "robot")
            episode = check_id(parsed.episode, "episode")
            res = decode(ScoreResult, payload, 8 << 20)
            check_id(res.model_id, "model id")
        except (InvalidId, Rejection) as exc:
            self.counters["scores_refused"] += 1
            self.reject(None, None, key, "invalid", f"score not recorded: {exc}", "score")
            return False
        if res.provisional:  # a score of an open episode so far: never the episode's score
            self.counters["scores_refused"] += 1
            return False
        if (res.fleet, res.robot, res.episode) != (fleet, robot, episode):
            self.counters["scores_refused"] += 1
            self.reject(None, None, key, "invalid", f"score body names {res.fleet}/{res.robot}/{res.episode}, "
                        f"its key {fleet}/{robot}/{episode}: not recorded", "score")
            return False
        ref = self.closed_index.get((fleet, robot, episode)) or self.layout.find(fleet, robot, episode)
        if ref is None:
            return False
        self.pending.pop((fleet, robot, episode), None)
        record = res.model_dump(mode="json")
        new = self.scores.record(ref, record)
        if self.catalogue is not None:  # also when not new here: a worker sharing the archive recorded it first
            self.catalogue.score(record)
        if new:
            self.counters["scores_recorded"] += 1
        return new

    def trajectory_bytes(self, fleet: str, robot: str, episode: str) -> bytes | None:
        """The archived trajectory JSON of a closed episode, or None."""
        try:
            ref = self.closed_index.get((fleet, robot, episode)) or self.layout.find(
                check_id(fleet), check_id(robot), check_id(episode))
        except InvalidId:
            return None
        if ref is None:
            return None
        path = self.layout.trajectory_path(ref)
        try:
            return path.read_bytes()
        except OSError:
            return None
