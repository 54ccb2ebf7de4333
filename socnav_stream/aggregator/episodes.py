"""The episode state machine of one robot: when episodes open and close, and what goes into them.

Opens on an `episode` start or on a live task; closes on end, abort, a new task, idle timeout (receive
clock of the robot's own samples, never the wall clock at a lagging queue), maximum duration (producer
clock), a confirmed clock jump, robot lost (liveliness), or shutdown (`--close-on-exit`). It does no I/O
of its own: archive writers are opened and episodes finished through the `Host` it is given.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

from socnav_stream.aggregator.accounting import RateLimiter, StreamSeq
from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules, same_task
from socnav_stream.wire import keys
from socnav_stream.wire.keys import InvalidId, check_id
from socnav_stream.wire.messages import EpisodeControl, RobotSample, Task

log = logging.getLogger("socnav.aggregator")


class Writer(Protocol):
    """What the state machine needs of an archive episode writer (`socnav_stream.archive.EpisodeWriter`)."""

    def add(self, stream: str, payload: bytes, receive_ns: int, publish_ns: int | None = None) -> None: ...

    def add_rejected(self, key: str, payload: bytes, reason: str, field: str, kind: str,
                     receive_ns: int) -> None: ...


@dataclass
class OpenEpisode:
    """One open episode: its builder (frames so far), archive writer and bookkeeping."""

    builder: EpisodeBuilder
    writer: Any
    ref: Any
    opened_rx: float
    last_robot_rx: float | None = None
    started: bool = False
    memory: int = 0  # estimated bytes held by the builder
    rejected_bytes: int = 0  # raw rejected payload bytes archived
    clock: tuple[float, float] | None = None  # (producer t, receive wall s) of the last accepted robot sample
    jumps: list[tuple[float, float, bytes, int]] = field(default_factory=list)  # unconfirmed clock jumps
    flags: list[str] = field(default_factory=list)
    resumed: bool = False
    lost_streams: dict[str, int] = field(default_factory=dict)  # samples reported lost, per stream


@dataclass
class RobotState:
    """Everything the aggregator tracks per robot."""

    fleet: str
    robot: str
    rate: RateLimiter  # robot, humans, objects
    control_rate: RateLimiter | None = None  # task, episode, env (created on the first one)
    env: tuple[Any, bytes, int] | None = None  # (message, raw payload, receive ns)
    task: tuple[Task, bytes, int] | None = None
    episode: OpenEpisode | None = None
    pre: deque[tuple[str, Any, bytes, int, float, int]] = field(default_factory=deque)
    pre_memory: int = 0
    last_rate_report: float = float("-inf")
    seq: dict[str, StreamSeq] = field(default_factory=dict)
    lost: int = 0
    lost_at: float | None = None  # when the liveliness token disappeared (receive clock)
    last_rx: float = 0.0  # last sample of any kind (for evicting idle state)
    from_start: bool = False  # its producer's first message was seen and nothing of it was ever archived
    instance: str | None = None  # its producer instance (order attachment, hex), once seen

    @property
    def memory(self) -> int:
        return self.pre_memory + (self.episode.memory if self.episode is not None else 0)


class Host(Protocol):
    """What the state machine calls back into (the `Aggregator` facade)."""

    rules: Rules

    def reject(self, fleet: str | None, robot: str | None, key: str, kind: str, reason: str, fld: str = "",
               sample_t: float | None = None) -> None: ...

    def open_episode(self, state: RobotState, rx: float, episode: str | None) -> OpenEpisode: ...

    def finish(self, ep: OpenEpisode, reason: str) -> None: ...

    def count(self, name: str, n: int = 1) -> None: ...

    def account(self, delta: int) -> None: ...

    def discard(self, ep: OpenEpisode) -> None: ...


def cost(stream: str, msg: Any, payload: bytes) -> int:
    """Estimated bytes the builder holds for one decoded sample (the memory budgets count these)."""
    if stream == "humans":
        kp = sum(len(p.keypoints) for p in msg.people if p.keypoints)
        return 120 + 250 * len(msg.people) + 24 * kp  # keypoints are packed doubles (assembly.py)
    if stream == "objects":
        return 120 + 220 * len(msg.objects)
    if stream == "robot":
        return 260
    return 200 + len(payload)  # task/env are held as decoded messages


class EpisodeMachine:
    """Per-robot episode decisions for decoded samples, on behalf of `host`."""

    def __init__(self, host: Host) -> None:
        self.host = host
        self.rules = host.rules
        self.link_down_at: float | None = None  # when this aggregator lost its last transport (see `expire`)
        self.quiet_until = float("-inf")  # idle timeouts count from here at the earliest (`Aggregator.start`)
        self.reconnected_at = float("-inf")  # when the transport last came back (`link_up`) or the samples
        # were subscribed after a restart (`Aggregator.listening`)

    # ------------------------------------------------------------------ samples

    def dispatch(self, state: RobotState, stream: str, msg: Any, payload: bytes, rx: float, rx_ns: int) -> None:
        """Apply one accepted sample of `stream` (decoded `msg`, raw `payload`) received at `rx`/`rx_ns`."""
        ep = state.episode
        if stream == "env":
            state.env = (msg, payload, rx_ns)
            if ep is not None:
                self._add(ep, stream, msg, payload, rx_ns)
            return
        if stream == "task":
            # an episode without a task yet (opened by a start, or resumed from a journal cut before its
            # task was written) takes this one; only a different task closes an episode
            if ep is not None and ep.builder.task is not None and not same_task(ep.builder.task, msg):
                self.close(state, "new-task")
                ep = None
            state.task = (msg, payload, rx_ns)
            if ep is None:
                self.host.open_episode(state, rx, None)  # archives the latched env and this task
                return
            self._add(ep, stream, msg, payload, rx_ns)
            return
        if stream == "episode":
            self.control(state, msg, payload, rx, rx_ns)
            return
        if ep is None:
            self.host.count("outside_episode")
            self._keep_before(state, stream, msg, payload, rx, rx_ns)
            return
        if stream == "robot":
            if self._clock_jump(state, ep, msg, payload, rx, rx_ns):
                return
            ep = state.episode
            assert ep is not None
            if len(ep.builder.robot_samples) and \
                    msg.t - ep.builder.robot_samples.times[0] > self.rules.max_duration:
                self.close(state, "max-duration")
                ep = self.host.open_episode(state, rx, None)
        self._add(ep, stream, msg, payload, rx_ns)
        if stream == "robot":
            ep.last_robot_rx = rx
            ep.clock = (msg.t, rx_ns / 1e9)
            ep.jumps.clear()
            if state.lost_at is not None and rx > state.lost_at:
                state.lost_at = None  # it is sending again: not lost

    def _add(self, ep: OpenEpisode, stream: str, msg: Any, payload: bytes, rx_ns: int) -> None:
        ep.writer.add(stream, payload, rx_ns, ns(msg.t))
        if ep.builder.add(stream, msg):
            c = cost(stream, msg, payload)
            ep.memory += c
            self.host.account(c)
        else:
            self.host.count("late")

    def _keep_before(self, state: RobotState, stream: str, msg: Any, payload: bytes, rx: float,
                     rx_ns: int) -> None:
        """Humans/objects before an episode opens: kept `pre_episode` s (and within the robot budget)."""
        pre = state.pre
        while pre and (rx - pre[0][4] > self.rules.pre_episode or len(pre) >= 2000):
            c = pre.popleft()[5]
            state.pre_memory -= c
            self.host.account(-c)
        if stream not in ("humans", "objects"):
            return
        c = cost(stream, msg, payload)
        if state.memory + c > self.rules.max_robot_memory:
            return  # the robot budget: older context is enough
        pre.append((stream, msg, payload, rx_ns, rx, c))
        state.pre_memory += c
        self.host.account(c)

    def _clock_jump(self, state: RobotState, ep: OpenEpisode, msg: Any, payload: bytes, rx: float,
                    rx_ns: int) -> bool:
        """A robot sample whose time jumps more than `clock_jump` s from the episode's clock (producer time
        against receive time) is archived raw but not used, so one bad sample never splits an episode.
        `clock_jump_confirm` consecutive consistent jumps mean the robot's clock was really stepped: the
        episode closes as `clock-jump` and the next one (same task) starts from those samples."""
        if ep.clock is None or self.rules.clock_jump <= 0:
            return False
        t0, w0 = ep.clock
        wall = rx_ns / 1e9
        jump = (msg.t - t0) - (wall - w0)
        if abs(jump) <= self.rules.clock_jump:
            return False
        if ep.jumps:
            jt, jw = ep.jumps[-1][0], ep.jumps[-1][1]
            if abs((msg.t - jt) - (wall - jw)) > self.rules.clock_jump:
                ep.jumps.clear()
        ep.jumps.append((msg.t, wall, payload, rx_ns))
        ep.writer.add("robot", payload, rx_ns, ns(msg.t))
        self.host.count("clock_jumps")
        key = keys.stream(state.fleet, state.robot, "robot")
        if len(ep.jumps) < self.rules.clock_jump_confirm:
            self.host.reject(state.fleet, state.robot, key, "clock",
                             f"t jumps {jump:+.3f} s against the episode's clock (more than the "
                             f"{self.rules.clock_jump:g} s clock-jump rule); archived, not used", "t", msg.t)
            return True
        jumped = list(ep.jumps)
        self.close(state, "clock-jump")
        new = self.host.open_episode(state, rx, None)
        for _t, _w, raw, r_ns in jumped:
            sample = RobotSample.model_validate_json(raw)
            self._add(new, "robot", sample, raw, r_ns)
            new.clock = (sample.t, r_ns / 1e9)
        new.last_robot_rx = rx
        return True

    def control(self, state: RobotState, msg: EpisodeControl, payload: bytes, rx: float, rx_ns: int) -> None:
        """An `episode` control message: start (or restart), end, abort."""
        ep = state.episode
        if msg.action == "start":
            wanted = None
            if msg.episode is not None:
                try:
                    wanted = check_id(msg.episode, "episode")
                except InvalidId as exc:
                    self.host.reject(state.fleet, state.robot, keys.stream(state.fleet, state.robot, "episode"),
                                     "invalid", f"{exc}; a generated id is used", "episode")
            if ep is not None and ep.resumed and wanted is not None and wanted == ep.builder.episode:
                ep.writer.add("episode", payload, rx_ns, ns(msg.t))  # a repeated start of a resumed episode
                return
            if ep is not None and (len(ep.builder.robot_samples) or ep.started):
                self.close(state, "restarted")
                ep = None
            elif ep is not None and wanted is not None and wanted != ep.builder.episode:
                self.host.discard(ep)  # opened by the task a moment ago, still empty: take the producer's id
                state.episode = ep = None
            if ep is None:
                ep = self.host.open_episode(state, rx, wanted)
            ep.started = True
            ep.writer.add("episode", payload, rx_ns, ns(msg.t))
            return
        if ep is None:
            return  # end/abort with nothing open: nothing to close
        ep.writer.add("episode", payload, rx_ns, ns(msg.t))
        self.close(state, (msg.reason or "end") if msg.action == "end" else "aborted")

    def close(self, state: RobotState, reason: str) -> None:
        """Close the robot's open episode (if any) with `reason`."""
        ep = state.episode
        if ep is None:
            return
        state.episode = None
        self.host.finish(ep, reason)

    # ------------------------------------------------------------------ time

    def link_down(self, now: float) -> None:
        """This aggregator has no transport any more (receive clock `now`): timeouts are suspended."""
        if self.link_down_at is None:
            self.link_down_at = now

    def link_up(self, states: Iterator[RobotState], now: float) -> None:
        """A transport is back at `now`: the idle clocks of open episodes and the robot-lost timers restart
        from `now`, so what the producers' caches recover has time to arrive (tokens still missing then
        close `lost_grace` s later). A robot not heard from since gets `outage_grace` s instead of
        `idle_timeout` (`expire`): with many robots, the routes to some producers take longer to come back."""
        if self.link_down_at is None:
            return
        self.link_down_at = None
        self.reconnected_at = now
        for state in states:
            ep = state.episode
            if ep is None:
                continue
            ep.last_robot_rx = max(now, ep.last_robot_rx if ep.last_robot_rx is not None else ep.opened_rx)
            if state.lost_at is not None:
                state.lost_at = max(state.lost_at, now)

    def suspended(self, now: float) -> bool:
        """Whether timeouts are suspended at `now`: no transport, for less than `outage_grace` s so far."""
        return self.link_down_at is not None and now - self.link_down_at < self.rules.outage_grace

    def expire(self, states: Iterator[RobotState], now: float) -> None:
        """Idle and robot-lost timeouts at processing position `now` (receive clock, monotonic s); none while
        the link is down (`link_down`), for at most `outage_grace` s, then the usual rules apply."""
        if self.suspended(now):
            return
        for state in states:
            ep = state.episode
            if ep is None:
                continue
            heard = ep.last_robot_rx
            last = max(heard if heard is not None else ep.opened_rx, self.quiet_until)
            if state.lost_at is not None and now - state.lost_at >= self.rules.lost_grace:
                state.lost_at = None
                self.close(state, "robot-lost")
            elif now - last > self.rules.idle_timeout:
                if (heard is None or heard <= self.reconnected_at) and \
                        now - self.reconnected_at < self.rules.outage_grace:
                    # no robot sample since the transport came back or this aggregator (re)subscribed: its
                    # routes, or Zenoh's history query of its stream, may not be done yet
                    continue
                self.close(state, "idle-timeout")


def ns(t: float) -> int:
    """Producer seconds to MCAP nanoseconds (t is already checked to be within what MCAP holds)."""
    return max(0, int(t * 1e9))
