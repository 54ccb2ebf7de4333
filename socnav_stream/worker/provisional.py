"""Provisional SN26 scores of open episodes, from cached per-kept-frame geometry (SN26_SPEC §B.14).

The aggregator sends the final frames of every open episode every few seconds of episode time
(`EpisodeFrames` on ``.../episodes/<episode>/frames``, see `aggregator.provisional`). For each delta,
`ProvisionalCore` scores the episode so far as if its latest frame were the last, and publishes a
`ScoreResult` with ``provisional: true`` and ``frames`` (raw frames covered) on
``.../episodes/<episode>/provisional``. It equals the final score of a trajectory cut after those frames.

Caching (§B.14): a frame kept by the sub-sampling rule (t − t_last_kept ≥ τ) stays kept whatever comes
after, and its per-step quantities depend only on itself, the raw frame before it and the previous kept
frame. So these are computed once, from a short raw window (`compute_steps` over the frames from the
previous kept frame on), and cached. Per delta only three things are recomputed: the tail step (the latest
frame, kept because it is last), the steps that depend on the end or on every earlier step
(accelerations, path efficiency, global nearest human, step_ratio, episode_end), and the normalised matrix
and the GRU from h₀ = 0 (hidden states cannot be cached: every step's step_ratio changes). Raw frames are
kept only from the last kept frame on, so the cache holds ~40 floats per kept step.

A changed wall list (new environment) drops the cache; the episode's provisional scores then restart with
the next delta from frame 0 only if that delta starts at 0 (else none are published until the episode
closes). Provisional results are never recorded as scores: they have their own key.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from socnav_stream.bus.service import BusService, Inbound
from socnav_stream.errors import SocnavError
from socnav_stream.features.arrays import EpisodeArrays
from socnav_stream.features.fast import parse_episode
from socnav_stream.features.matrix import feature_matrix
from socnav_stream.features.names import FEATURE_NAMES, N_STEP_FEATURES
from socnav_stream.features.steps import FRAME_THRESHOLD, Steps, accelerations, compute_steps, round32
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, decode, encode
from socnav_stream.wire.messages import EpisodeFrames, ScoreResult

log = logging.getLogger("socnav.provisional")
STEP_NAMES = FEATURE_NAMES[:N_STEP_FEATURES]
_GLOBAL = ("acceleration_x", "acceleration_y", "global_dist_nearest_hum", "path_efficiency_ratio", "step_ratio",
           "episode_end")
_CACHED = tuple(n for n in STEP_NAMES if n not in _GLOBAL)
MAX_DELTA_BYTES = 64 << 20


def concat(parts: list[EpisodeArrays]) -> EpisodeArrays:
    """Frames of several `EpisodeArrays` in order, re-padded to the largest people/object count."""
    if len(parts) == 1:
        return parts[0]

    def pad(arrs: list[np.ndarray], masks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        m = max(a.shape[1] for a in arrs)
        width = arrs[0].shape[2]
        out = np.zeros((sum(a.shape[0] for a in arrs), m, width))
        mask = np.zeros((out.shape[0], m), dtype=bool)
        i = 0
        for a, k in zip(arrs, masks, strict=True):
            out[i:i + a.shape[0], :a.shape[1]] = a
            mask[i:i + a.shape[0], :a.shape[1]] = k
            i += a.shape[0]
        return out, mask

    people, pm = pad([p.people for p in parts], [p.people_mask for p in parts])
    objects, om = pad([p.objects for p in parts], [p.objects_mask for p in parts])
    last = parts[-1]
    return EpisodeArrays(np.concatenate([p.t for p in parts]), np.concatenate([p.robot for p in parts]),
                         np.concatenate([p.goal for p in parts]), people, pm, objects, om, last.walls,
                         parts[0].robot_circle)


@dataclass
class EpisodeCache:
    """Cached per-kept-step quantities of one open episode, and the raw frames from its last kept frame on.

    mode, tau: the model's feature mode and sub-sampling interval.
    """

    mode: str
    tau: float = FRAME_THRESHOLD
    n_raw: int = 0
    tail: EpisodeArrays | None = None  # raw frames tail_start..n_raw-1 (tail_start: the last kept frame)
    tail_start: int = 0
    last_kept_t: float = -np.inf
    kept: list[int] = field(default_factory=list)  # raw indices of the kept (threshold) frames
    t: list[float] = field(default_factory=list)
    xy: list[np.ndarray] = field(default_factory=list)  # per block: (k, 2) robot world x, y
    values: dict[str, list[np.ndarray]] = field(default_factory=lambda: {n: [] for n in _CACHED})
    walls: np.ndarray | None = None
    unprocessed: list[int] = field(default_factory=list)  # kept frames not cached yet (fewer than 2 at first)

    def add(self, frames: EpisodeArrays) -> None:
        """Append raw frames (the next ones of the episode); computes the newly kept steps."""
        if frames.n == 0:
            return
        base = self.n_raw
        self.tail = frames if self.tail is None else concat([self.tail, frames])
        self.n_raw += frames.n
        tol = 1e-9 if self.mode == "clean" else 0.0
        new = []
        last = self.last_kept_t
        for i, ti in enumerate(frames.t.tolist()):
            if ti - last >= self.tau - tol:
                new.append(base + i)
                last = ti
        self.last_kept_t = last
        first_block = not self.kept
        new = self.unprocessed + new
        if len(new) < (2 if first_block else 1):
            self.unprocessed = new  # compute_steps needs two kept steps: wait for the second
            return
        self.unprocessed = []
        # window: from the previous kept frame (or frame 0) to the newest kept frame
        lo = self.tail_start
        hi = new[-1]
        window = self.tail.take(np.arange(lo - self.tail_start, hi - self.tail_start + 1))
        steps = compute_steps(window, self.mode, self.tau)  # type: ignore[arg-type]
        skip = 0 if first_block else 1  # the window's step 0 is the previous kept frame: cached already
        got = (steps.index[skip:] + lo).tolist()
        if got != new:  # cannot happen for increasing timestamps (the aggregator's frames are)
            raise SocnavError(f"provisional cache: kept frames {got} != {new}")
        self._store(steps, skip)
        self.kept += new
        # drop raw frames before the newest kept one (no later step looks further back)
        self.tail = self.tail.take(np.arange(hi - self.tail_start, self.n_raw - self.tail_start))
        self.tail_start = hi

    def _store(self, steps: Steps, skip: int) -> None:
        self.t += steps.t[skip:].tolist()
        self.xy.append(steps.world[skip:, :2])
        for n in _CACHED:
            self.values[n].append(steps.values[n][skip:])

    def steps(self) -> Steps:
        """The per-step quantities of the episode so far, its latest raw frame taken as the last (§B.14)."""
        if self.n_raw < 2 or self.tail is None:
            raise SocnavError("fewer than 2 frames")
        if not self.kept:  # nothing cached yet: the tail is the whole episode
            return compute_steps(self.tail, self.mode, self.tau)  # type: ignore[arg-type]
        vals = {n: list(v) for n, v in self.values.items()}
        t = list(self.t)
        xy = list(self.xy)
        kept = list(self.kept)
        last = self.n_raw - 1
        if kept[-1] != last:  # the tail step: the latest frame, kept because it is the last
            steps = compute_steps(self.tail, self.mode, self.tau)  # type: ignore[arg-type]
            for n in _CACHED:
                vals[n].append(steps.values[n][1:])
            t += steps.t[1:].tolist()
            xy.append(steps.world[1:, :2])
            kept.append(last)
        v = {n: np.concatenate(a) for n, a in vals.items()}
        T = len(kept)
        ta = np.asarray(t)
        pos = np.concatenate(xy)
        f32 = (lambda a: a) if self.mode == "clean" else round32
        travelled = f32(np.hypot(np.diff(pos[:, 0], prepend=pos[0, 0]), np.diff(pos[:, 1], prepend=pos[0, 1])))
        path_length = np.cumsum(travelled)
        with np.errstate(invalid="ignore", divide="ignore"):
            path_eff = np.clip(v["dist_goal"][0] / path_length, 0.0, 1.0)
        flags: tuple[str, ...] = ()
        if np.isnan(path_eff).any():
            if self.mode == "clean":
                path_eff = np.where(np.isnan(path_eff), 1.0, path_eff)
            else:
                flags = ("path-efficiency-nan",)
        v["acceleration_x"], v["acceleration_y"] = accelerations(v["speed_x"], v["speed_y"], ta)
        v["global_dist_nearest_hum"] = np.minimum.accumulate(v["dist_nearest_hum"])
        v["path_efficiency_ratio"] = path_eff
        ka = np.asarray(kept, dtype=np.int64)
        v["step_ratio"] = ka / float(last)
        v["episode_end"] = (np.arange(T) == T - 1).astype(float)
        return Steps(ka, self.n_raw, ta, np.zeros((T, 3)), v, np.zeros(T, dtype=np.int64), np.zeros(0), flags,
                     self.mode, path_length)

    @property
    def size(self) -> int:
        """Approximate bytes held."""
        tail = 0 if self.tail is None else self.tail.people.nbytes + self.tail.objects.nbytes + self.tail.n * 88
        return len(self.kept) * (len(_CACHED) + 3) * 8 + tail


@dataclass
class _Track:
    cache: EpisodeCache
    context: Any = None  # the resolved context (re-resolved when the task's context changes)
    context_key: Any = None
    last: float = 0.0  # monotonic time of the last delta
    dead: str = ""  # why this episode gets no more provisional scores


class ProvisionalCore:
    """Per-episode caches and provisional scores; Zenoh-free.

    scorer: the SN26 scorer (its feature mode and τ), or a callable returning the current one (a hot swap
        drops the caches); publish: `publish(key, payload)`; ident: worker id;
    owns: optional `(fleet, robot, episode) -> bool` (only the episode's scoring owner scores it);
    max_episodes: caches kept at once (least recently updated dropped); ttl: seconds without a delta
    after which a cache is dropped; clock/monotonic: wall and monotonic clocks.
    """

    def __init__(self, scorer: Scorer | Callable[[], Scorer], publish: Callable[[str, bytes], Any], *,
                 ident: str = "provisional",
                 owns: Callable[[str, str, str], bool] | None = None, max_episodes: int = 20000,
                 ttl: float = 120.0, clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self._source = None if isinstance(scorer, Scorer) else scorer
        self.scorer: Scorer = scorer if isinstance(scorer, Scorer) else scorer()
        self.publish = publish
        self.ident = ident
        self.owns = owns
        self.max_episodes = max_episodes
        self.ttl = ttl
        self.clock = clock
        self.monotonic = monotonic
        self.tracks: OrderedDict[tuple[str, str, str], _Track] = OrderedDict()
        self._closed: OrderedDict[tuple[str, str, str], None] = OrderedDict()  # no provisional after the close
        self.counters = {"provisional_published": 0, "provisional_failed": 0, "provisional_refused": 0,
                         "provisional_gaps": 0}

    def offer(self, key: str, payload: bytes) -> ScoreResult | None:
        """One `EpisodeFrames` delta: update the episode's cache and publish its provisional score."""
        parsed = keys.parse(key)
        if parsed is None or parsed.kind != "frames" or parsed.episode is None:
            return None
        try:
            eid = (keys.check_id(parsed.fleet), keys.check_id(parsed.robot), keys.check_id(parsed.episode))
            msg = decode(EpisodeFrames, payload, MAX_DELTA_BYTES)
        except (SocnavError, Rejection) as exc:
            self.counters["provisional_refused"] += 1
            log.warning("provisional: refused %s: %s", key, exc)
            return None
        if (msg.fleet, msg.robot, msg.episode) != eid:
            self.counters["provisional_refused"] += 1
            return None
        if eid in self._closed or (self.owns is not None and not self.owns(*eid)):
            return None
        if self._source is not None and self._source() is not self.scorer:
            self.scorer = self._source()  # a new model: its features may differ, start over
            self.tracks.clear()
        track = self.tracks.get(eid)
        info = self.scorer.info
        if track is None:
            if msg.start != 0:
                self.counters["provisional_gaps"] += 1  # joined mid-episode: no prefix to score
                return None
            track = self.tracks[eid] = _Track(EpisodeCache(info.feature_mode, info.frame_threshold))
        self.tracks.move_to_end(eid)
        track.last = self.monotonic()
        while len(self.tracks) > self.max_episodes:
            self.tracks.popitem(last=False)
        if track.dead:
            return None
        cache = track.cache
        if msg.start != cache.n_raw:
            track.dead = f"frames {cache.n_raw}.. expected, {msg.start}.. received"
            self.counters["provisional_gaps"] += 1
            return None
        try:
            # the delta is a trajectory fragment: the fast reader validates it with the file rules
            arrays = parse_episode(payload, key).arrays if msg.sequence else None
            walls = np.asarray(msg.walls, dtype=float).reshape(-1, 4)
            if cache.walls is not None and not np.array_equal(walls, cache.walls):
                if msg.start != 0:
                    track.dead = "the walls changed"
                    return None
            cache.walls = walls
            if arrays is not None:
                cache.add(arrays)
            ckey = (tuple(msg.context_values) if msg.context_values else None, msg.context)
            if track.context is None or ckey != track.context_key:
                values = [float(x) for x in msg.context_values] if msg.context_values else None
                track.context = self.scorer.resolve(arrays_context(msg), values if values else msg.context)
                track.context_key = ckey
            t0 = time.perf_counter()
            steps = cache.steps()
            matrix = feature_matrix(steps, track.context.values)
            if not np.isfinite(matrix).all():
                raise SocnavError("features contain NaN")
            value = float(self.scorer.infer([matrix])[0])
            ms = (time.perf_counter() - t0) * 1e3
        except SocnavError as exc:
            self.counters["provisional_failed"] += 1
            log.debug("provisional %s: %s", key, exc)
            return None
        out = ScoreResult(fleet=eid[0], robot=eid[1], episode=eid[2], model_id=info.model_id, flavour=info.flavour,
                          training_data=info.training_data, feature_mode=info.feature_mode, score=value,
                          steps=steps.n, context=track.context.as_dict(), scored_at=self.clock(), worker=self.ident,
                          provisional=True, frames=cache.n_raw, timings_ms={"score": ms})
        self.publish(keys.provisional(*eid), encode(out))
        self.counters["provisional_published"] += 1
        return out

    def closed(self, key: str) -> None:
        """The episode of this key (any ``.../episodes/<id>/...`` key) closed: drop its cache."""
        parsed = keys.parse(key)
        if parsed is not None and parsed.episode is not None:
            eid = (parsed.fleet, parsed.robot, parsed.episode)
            self.tracks.pop(eid, None)
            self._closed[eid] = None
            while len(self._closed) > self.max_episodes:
                self._closed.popitem(last=False)

    def expire(self) -> None:
        """Drop caches without a delta for `ttl` seconds (a missed close)."""
        now = self.monotonic()
        while self.tracks:
            k, tr = next(iter(self.tracks.items()))
            if now - tr.last < self.ttl:
                break
            del self.tracks[k]


@dataclass
class _ContextOnly:
    context_description: str | None


def arrays_context(msg: EpisodeFrames) -> Any:
    """What `Scorer.resolve` needs of the episode: its context description (the task's context)."""
    return _ContextOnly(msg.context)


class ProvisionalService(BusService):
    """The provisional stage on the bus, beside a worker (its own queue and thread; started by
    `WorkerService` unless disabled): ``.../frames`` deltas in, ``.../provisional`` results out; the
    episode's ``.../closed`` announcement drops its cache.

    session: an open Zenoh session; scorer: the SN26 scorer (shared with the worker: onnxruntime sessions
    are thread-safe); key_exprs: the worker's key expressions; ident: service id; owner: optional
    `(fleet, robot, episode) -> worker id` with `me` (score only the episodes this worker owns).
    subscribe_closed: subscribe to the announcements itself; False: the worker beside it passes their keys
        to `closed_seen` (from its Zenoh callback: the same moment, without a second copy of each payload).
    idle: optional event set while the final scoring beside it has nothing to do: a delta waits for it (at
        most `yield_s` seconds), so a provisional score never competes with a close for the GIL.
    """

    def __init__(self, session: Any, scorer: Scorer | Callable[[], Scorer], *,
                 key_exprs: tuple[str, ...] = ("socnav/**",), ident: str | None = None,
                 owner: Callable[[str, str, str], str] | None = None, me: str = "", queue_size: int = 2000,
                 subscribe_closed: bool = True, idle: threading.Event | None = None, yield_s: float = 0.25) -> None:
        owns = (lambda f, r, e: owner(f, r, e) == me) if owner is not None else None
        self.core = ProvisionalCore(scorer, self.publish, ident=ident or "provisional", owns=owns)
        super().__init__(session, role="worker", ident=ident, priority_size=1000, bulk_size=queue_size,
                         publish_status=False, token=False, counters=self.core.counters)
        self.key_exprs = key_exprs
        self.subscribe_closed = subscribe_closed
        self.idle = idle
        self.yield_s = yield_s
        self._next_expire = 0.0

    def on_start(self) -> None:
        for kx in sorted({_narrow(k, "frames") for k in self.key_exprs}):
            self.subscribe(kx, "frames")  # bulk: a full queue drops deltas, never blocks Zenoh
        if self.subscribe_closed:
            for kx in sorted({_narrow(k, "closed") for k in self.key_exprs}):
                self.subscribe(kx, "closed", priority=True)

    def closed_seen(self, key: str) -> None:
        """An announcement on `key` was received (any thread, O(1)): its cache is dropped."""
        self.post("closed", key=key)

    def handle_batch(self, batch: list[Inbound]) -> None:  # type: ignore[override]
        for item in batch:  # priority (closed) items come first: a delta behind its close is ignored
            if item.kind == "closed":
                self._safe(self.core.closed, item.key)
            else:
                if self.idle is not None:
                    self.idle.wait(self.yield_s)
                self._safe(self.core.offer, item.key, item.payload)

    def tick(self, now: float) -> None:
        if now >= self._next_expire:
            self._next_expire = now + 10.0
            self.core.expire()


def _narrow(kx: str, leaf: str) -> str:
    """`socnav/fleetA/**` → `socnav/fleetA/*/episodes/*/<leaf>` (fleet and robot chunks kept)."""
    parts = kx.split("/")
    fleet = parts[1] if len(parts) > 2 and parts[1] != "**" else "*"
    robot = parts[2] if len(parts) > 3 and parts[2] != "**" else "*"
    return keys.episode_key(fleet, robot, "*", leaf)
