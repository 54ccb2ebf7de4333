"""The aggregator's logic, free of Zenoh: one state machine per robot, archive writing, announcements.

Driven by `handle_sample` (every received sample, in arrival order), `robot_lost`, `record_score` and
`tick` (timeouts, flushing). Everything it sends goes through `publish(key, payload)`, so the service
can put it on Zenoh and tests can collect it.

Episode life: opens on an `episode` start or on a live task; closes on end, abort, a new task, idle
timeout, maximum duration, robot lost (liveliness), shutdown, or is recovered after a crash.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules, same_task
from socnav_stream.archive import EpisodeArchive, iter_active, read_episode, record_score, score_into_mcap
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, decode, encode
from socnav_stream.wire.keys import InvalidId, check_id
from socnav_stream.wire.messages import (
    STREAM_MODELS,
    ArchivePaths,
    EpisodeClosed,
    EpisodeControl,
    ErrorRecord,
    ScoreResult,
    Task,
)

log = logging.getLogger("socnav.aggregator")
Publish = Callable[[str, bytes], None]


@dataclass
class _Open:
    builder: EpisodeBuilder
    archive: EpisodeArchive
    opened_rx: float
    last_robot_rx: float | None = None
    started: bool = False


@dataclass
class RobotState:
    fleet: str
    robot: str
    env: tuple[Any, bytes, int] | None = None  # (message, raw payload, receive ns)
    task: tuple[Task, bytes, int] | None = None
    episode: _Open | None = None
    pre: deque[tuple[str, Any, bytes, int, float]] = field(default_factory=lambda: deque(maxlen=2000))
    rate_window: deque[float] = field(default_factory=deque)
    throttled: int = 0
    last_throttle_report: float = float("-inf")
    last_seq: dict[str, int] = field(default_factory=dict)
    lost: int = 0
    lost_at: float | None = None  # when the liveliness token disappeared (receive clock)


class Aggregator:
    def __init__(self, archive_root: str | os.PathLike[str], publish: Publish, *, rules: Rules | None = None,
                 source: str = "aggregator", defer: Callable[[Callable[[], None]], None] | None = None) -> None:
        self.root = Path(archive_root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.publish = publish
        self.rules = rules or Rules()
        self.source = source
        self.robots: dict[tuple[str, str], RobotState] = {}
        self.counters: dict[str, int] = {k: 0 for k in ("samples", "rejected", "late", "outside_episode", "lost",
                                                          "episodes_closed", "throttled", "queue_dropped",
                                                          "scores_recorded")}
        self.closed_index: dict[tuple[str, str, str], Path] = {}
        self.defer = defer or (lambda job: job())  # where slow archive maintenance runs
        self._seq = 0

    # ------------------------------------------------------------------ errors

    def reject(self, fleet: str | None, robot: str | None, key: str, kind: str, reason: str, fld: str = "",
               sample_t: float | None = None) -> None:
        self.counters["rejected"] += 1
        rec = ErrorRecord(fleet=fleet, robot=robot, key=key, kind=kind, field=fld, reason=reason,  # type: ignore[arg-type]
                          sample_t=sample_t, received_at=time.time(), source=self.source)
        target = keys.errors(fleet, robot) if fleet and robot else keys.SERVICE_ERRORS
        log.warning("rejected sample: robot=%s/%s key=%s field=%s kind=%s reason=%s", fleet, robot, key,
                    fld or "-", kind, reason)
        self.publish(target, encode(rec))

    # ------------------------------------------------------------------ input

    def handle_sample(self, key: str, payload: bytes, rx: float | None = None, rx_ns: int | None = None,
                      latched: bool = False) -> None:
        """One received sample. Never raises for bad input: it is rejected with an error record instead.

        `latched` marks env/task values fetched from a producer's queryable (a late join): they update
        the robot's state but do not open an episode."""
        rx = time.monotonic() if rx is None else rx
        rx_ns = time.time_ns() if rx_ns is None else rx_ns
        parsed = keys.parse(key)
        if parsed is None or parsed.kind not in STREAM_MODELS:
            return  # not a producer stream (announcements, scores, errors, other services)
        try:
            fleet, robot = check_id(parsed.fleet, "fleet"), check_id(parsed.robot, "robot")
        except InvalidId as exc:
            self.reject(None, None, key, "bad-key", str(exc), "key")
            return
        state = self.robots.get((fleet, robot))
        if state is None:
            state = self.robots[(fleet, robot)] = RobotState(fleet, robot)
        if not self._within_rate(state, rx, key):
            return
        stream = parsed.kind
        try:
            msg = decode(STREAM_MODELS[stream], payload, self.rules.max_message_bytes)
        except Rejection as rej:
            self.reject(fleet, robot, key, rej.kind, rej.reason, rej.field)
            if state.episode is not None and rej.kind != "oversize":
                state.episode.builder.rejected += 1
                state.episode.archive.add_rejected(key, payload, rej.reason, rej.field, rej.kind, rx_ns)
            return
        self.counters["samples"] += 1
        seq = getattr(msg, "seq", None)
        if seq is not None:
            self._check_seq(state, stream, seq, key, msg.t)
        if latched:
            if stream == "env":
                state.env = (msg, payload, rx_ns)
            elif stream == "task" and state.episode is None:
                state.task = (msg, payload, rx_ns)
            return
        try:
            self._dispatch(state, stream, msg, payload, rx, rx_ns)
        except OSError as exc:  # the archive disk: report, keep serving the other robots
            self.reject(fleet, robot, key, "internal", f"archive write failed: {exc}")

    def _check_seq(self, state: RobotState, stream: str, seq: int, key: str, t: float) -> None:
        """Producer sequence numbers: a forward gap means samples were lost on the way (e.g. while a
        router restarted); it is counted and reported, never silent. A reset to 0 is a restarted producer."""
        last = state.last_seq.get(stream)
        state.last_seq[stream] = seq if last is None or seq > last or seq == 0 else last
        if last is not None and seq > last + 1:
            gap = seq - last - 1
            state.lost += gap
            self.counters["lost"] += gap
            if state.episode is not None:
                state.episode.builder.lost += gap
            self.reject(state.fleet, state.robot, key, "lost",
                        f"{gap} {stream} sample(s) missing before seq {seq} (lost in transit)", "seq", t)

    def _within_rate(self, state: RobotState, rx: float, key: str) -> bool:
        window = state.rate_window
        window.append(rx)
        while window and rx - window[0] > 1.0:
            window.popleft()
        if len(window) <= self.rules.rate_limit:
            return True
        window.pop()
        state.throttled += 1
        self.counters["throttled"] += 1
        if rx - state.last_throttle_report >= 1.0:
            self.reject(state.fleet, state.robot, key, "rate-limit",
                        f"more than {self.rules.rate_limit:g} samples/s; {state.throttled} dropped so far")
            state.last_throttle_report = rx
        return False

    def _dispatch(self, state: RobotState, stream: str, msg: Any, payload: bytes, rx: float, rx_ns: int) -> None:
        ep = state.episode
        if stream == "env":
            state.env = (msg, payload, rx_ns)
            if ep is not None:
                ep.archive.add(stream, payload, rx_ns, _ns(msg.t))
                ep.builder.add(stream, msg)
            return
        if stream == "task":
            if ep is not None and not same_task(ep.builder.task, msg):
                self.close(state, "new-task")
                ep = None
            state.task = (msg, payload, rx_ns)
            if ep is None:
                self._open(state, rx)  # archives the latched env and this task
                return
            ep.archive.add(stream, payload, rx_ns, _ns(msg.t))
            ep.builder.add(stream, msg)
            return
        if stream == "episode":
            self._control(state, msg, payload, rx, rx_ns)
            return
        if ep is None:
            self.counters["outside_episode"] += 1
            state.pre.append((stream, msg, payload, rx_ns, rx))
            return
        if stream == "robot" and len(ep.builder.robot_samples) and \
                msg.t - ep.builder.robot_samples.times[0] > self.rules.max_duration:
            self.close(state, "max-duration")
            ep = self._open(state, rx)
        ep.archive.add(stream, payload, rx_ns, _ns(msg.t))
        if not ep.builder.add(stream, msg):
            self.counters["late"] += 1
        if stream == "robot":
            ep.last_robot_rx = rx
            if state.lost_at is not None and rx > state.lost_at:
                state.lost_at = None  # it is sending again: not lost

    def _control(self, state: RobotState, msg: EpisodeControl, payload: bytes, rx: float, rx_ns: int) -> None:
        ep = state.episode
        if msg.action == "start":
            wanted = None
            if msg.episode is not None:
                try:
                    wanted = check_id(msg.episode, "episode")
                except InvalidId as exc:
                    self.reject(state.fleet, state.robot, keys.stream(state.fleet, state.robot, "episode"),
                                "invalid", f"{exc}; a generated id is used", "episode")
            if ep is not None and (len(ep.builder.robot_samples) or ep.started):
                self.close(state, "restarted")
                ep = None
            elif ep is not None and wanted is not None and wanted != ep.builder.episode:
                ep.archive.discard()  # opened by the task a moment ago, still empty: take the producer's id
                state.episode = ep = None
            if ep is None:
                ep = self._open(state, rx, wanted)
            ep.started = True
            ep.archive.add("episode", payload, rx_ns, _ns(msg.t))
            return
        if ep is None:
            return  # end/abort with nothing open: nothing to close
        ep.archive.add("episode", payload, rx_ns, _ns(msg.t))
        self.close(state, (msg.reason or "end") if msg.action == "end" else "aborted")

    # ------------------------------------------------------------------ open / close

    def _new_id(self) -> str:
        self._seq += 1
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        return f"ep-{stamp}-{os.urandom(3).hex()}-{self._seq:04d}"

    def _open(self, state: RobotState, rx: float, episode: str | None = None) -> _Open:
        eid = episode or self._new_id()
        if (state.fleet, state.robot, eid) in self.closed_index:
            eid = self._new_id()
        builder = EpisodeBuilder(state.fleet, state.robot, eid, self.rules)
        archive = EpisodeArchive(self.root, state.fleet, state.robot, eid, flush_interval=self.rules.flush_interval,
                                 meta={"aggregator": self.source})
        ep = _Open(builder, archive, rx)
        for stream, latched in (("env", state.env), ("task", state.task)):
            if latched is not None:
                msg, payload, rx_ns = latched
                archive.add(stream, payload, rx_ns, _ns(msg.t))
                builder.add(stream, msg)
        for stream, msg, payload, rx_ns, when in state.pre:
            if stream in ("humans", "objects") and rx - when <= self.rules.pre_episode:
                archive.add(stream, payload, rx_ns, _ns(msg.t))
                builder.add(stream, msg)
        state.pre.clear()
        state.episode = ep
        log.info("episode opened: %s/%s %s", state.fleet, state.robot, eid)
        return ep

    def close(self, state: RobotState, reason: str) -> EpisodeClosed | None:
        ep = state.episode
        if ep is None:
            return None
        state.episode = None
        return self._finish(ep.builder, ep.archive, reason)

    def _finish(self, b: EpisodeBuilder, archive: EpisodeArchive, reason: str) -> EpisodeClosed:
        traj = b.trajectory(reason, self.source)
        task = b.task
        closed_at = time.time()
        meta = {"reason": reason, "frames": str(len(traj["sequence"])), "late_samples": str(b.late),
                "lost_samples": str(b.lost),
                "rejected_samples": str(b.rejected), "closed_at": repr(closed_at),
                "task": task.model_dump_json() if task else "", "context": (task.context or "") if task else ""}
        data = json.dumps(traj, allow_nan=False).encode()  # serialised once: JSON file, attachment, size
        mcap_path, json_path = archive.close(data, meta)
        self.closed_index[(b.fleet, b.robot, b.episode)] = json_path
        times = b.robot_samples.times
        msg = EpisodeClosed(
            fleet=b.fleet, robot=b.robot, episode=b.episode, reason=reason,
            t_start=times[0] if times else 0.0, t_end=times[-1] if times else 0.0, frames=len(traj["sequence"]),
            samples=dict(b.counts), late_samples=b.late, rejected_samples=b.rejected, lost_samples=b.lost,
            task=task.model_dump(exclude_none=True) if task else None, context=task.context if task else None,
            context_values=list(task.context_values) if task and task.context_values else None,
            archive=ArchivePaths(mcap=str(mcap_path), trajectory=str(json_path)), aggregator=self.source,
            closed_at=closed_at)
        if len(data) <= self.rules.inline_limit:
            msg.trajectory = traj
        self.counters["episodes_closed"] += 1
        log.info("episode closed: %s/%s %s reason=%s frames=%d", b.fleet, b.robot, b.episode, reason,
                 len(traj["sequence"]))
        self.publish(keys.closed(b.fleet, b.robot, b.episode), encode(msg))
        return msg

    def robot_lost(self, fleet: str, robot: str, now: float | None = None) -> None:
        """The robot's liveliness token went away: close its episode after `lost_grace` unless it returns."""
        state = self.robots.get((fleet, robot))
        if state is not None and state.episode is not None:
            state.lost_at = time.monotonic() if now is None else now

    def robot_alive(self, fleet: str, robot: str) -> None:
        state = self.robots.get((fleet, robot))
        if state is not None:
            state.lost_at = None

    def tick(self, now: float | None = None) -> None:
        """Idle timeouts and bounded flushing; call often (the service does, every 50 ms)."""
        now = time.monotonic() if now is None else now
        for state in list(self.robots.values()):
            ep = state.episode
            if ep is None:
                continue
            last = ep.last_robot_rx if ep.last_robot_rx is not None else ep.opened_rx
            if state.lost_at is not None and now - state.lost_at >= self.rules.lost_grace:
                state.lost_at = None
                self.close(state, "robot-lost")
            elif now - last > self.rules.idle_timeout:
                self.close(state, "idle-timeout")
            else:
                ep.archive.maybe_flush()

    def shutdown(self, reason: str = "shutdown") -> None:
        for state in list(self.robots.values()):
            self.close(state, reason)

    def open_episodes(self) -> dict[str, str]:
        return {f"{f}/{r}": s.episode.builder.episode for (f, r), s in self.robots.items() if s.episode}

    # ------------------------------------------------------------------ scores

    def record_score(self, payload: bytes) -> bool:
        """Record a published score in the archive, for episodes this aggregator archived."""
        try:
            res = decode(ScoreResult, payload, 8 << 20)
        except Rejection:
            return False
        path = self.closed_index.get((res.fleet, res.robot, res.episode))
        if path is None:
            try:
                check_id(res.fleet), check_id(res.robot), check_id(res.episode)
            except InvalidId:
                return False
            found = sorted((self.root / res.fleet / res.robot).glob(f"*/{res.episode}.json"))
            if not found:
                return False
            path = found[0]
        result = res.model_dump(mode="json")
        new = record_score(path, result, mcap=False)
        if new:
            self.counters["scores_recorded"] += 1
            self.defer(lambda: score_into_mcap(path, result))
        return new

    # ------------------------------------------------------------------ recovery

    def recover(self) -> list[EpisodeClosed]:
        """Finish every `.active` file left by a crash: replay its samples, close with reason `recovered`."""
        out = []
        for pending in sorted(self.root.rglob("*.mcap.active.recovering")):
            # a crash during an earlier recovery: the original is the source of truth, not the partial copy
            os.replace(pending, pending.with_name(pending.name.removesuffix(".recovering")))
        for active in iter_active(self.root):
            read = read_episode(active)
            info = read.meta.get("socnav.episode", {})
            try:
                fleet, robot = check_id(info["fleet"]), check_id(info["robot"])
                eid = check_id(info["episode"])
            except (KeyError, InvalidId):
                log.error("cannot recover %s: no valid socnav.episode metadata; left in place", active)
                continue
            opened = float(info.get("opened_at", "0") or 0)
            stale = active.with_name(active.name + ".recovering")
            os.replace(active, stale)
            builder = EpisodeBuilder(fleet, robot, eid, self.rules)
            archive = EpisodeArchive(self.root, fleet, robot, eid, opened_at=opened or None,
                                     flush_interval=self.rules.flush_interval,
                                     meta={"aggregator": self.source, "recovered_from": active.name})
            for s in read.samples:
                if s.stream == "rejected":
                    archive.add("rejected", s.payload, s.receive_ns, s.publish_ns)
                    builder.rejected += 1
                    continue
                model = STREAM_MODELS.get(s.stream)
                if model is None:
                    continue
                try:
                    msg = decode(model, s.payload, 1 << 30)
                except Rejection:
                    continue
                archive.add(s.stream, s.payload, s.receive_ns, s.publish_ns)
                if s.stream != "episode":
                    builder.add(s.stream, msg)
            out.append(self._finish(builder, archive, "recovered"))
            stale.unlink()
            log.info("recovered %s (%d samples%s)", active, len(read.samples), ", truncated" if read.truncated else "")
        return out


def _ns(t: float) -> int:
    return max(0, int(t * 1e9))
