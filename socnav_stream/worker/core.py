"""The scoring worker's core, without Zenoh: announcements in, score results out (published).

`ScoringCore` is given plain callables: `publish(key, payload)` and optionally `fetch(fleet, robot, episode)
-> trajectory JSON bytes | None`; the service (`worker.service.WorkerService`) wires them to the bus.

* **Decoding** happens here, on the processing thread, never in a Zenoh callback, and only by the
  episode's owner (chosen from the key's ids). Ids in the key and in the body must be valid
  (`keys.check_id`) and equal; output keys and file names use only those ids. An inline trajectory is
  decoded with the header in one pass (`read_announcement`: header fields as raw JSON for the wire model,
  the trajectory straight into the fast reader's arrays); anything unusual takes the general path
  (`split_inline`, the wire model, `features.fast.parse_episode`), which words every error.
* **Order on the processing thread**: a batch's results are published first, then recorded (archive
  score record, catalogue); each result carries ``timings_ms`` ``decode`` (the announcement's decode),
  ``wait`` (reception → scoring starts, with the decode), ``prepare`` and ``score_batch``.
* **Choosing**: an `assign.Rendezvous` (failover over live workers) or `assign.StaticShard` decides the
  owner of each episode. Episodes of other live workers are remembered (bounded) so that when their
  owner's token disappears, the new owner scores them — unless a score for them has been seen.
* **Exactly once**: same episode + model → one record, ever. A result is remembered (bounded LRU of its
  bytes) and re-published unchanged for a repeated announcement; the archive's `ScoreStore` is checked
  too, so an episode scored before a restart is not scored again.
* **Trajectory**: inline in the announcement, else from this worker's own archive root (through
  `Layout`, resolved path checked to lie inside the root; paths named in an announcement are never
  followed), else `fetch`. An unavailable trajectory is a transient failure: an error record, no
  result, so a re-announcement retries. An invalid trajectory or a context that cannot be resolved is a
  final failure: a result with ``score: null`` and `error` (not counted as scored).
* **Catch-up**: `catch_up()` queues archived episodes of this worker without a record for its model
  (idempotent; the service calls it at start and then periodically). With a catalogue it asks
  `catalogue.unscored(model_id)` instead of walking the whole archive (the archive's score records are
  still checked before anything is scored).
* **Model switch** (`switch(scorer)`, hot swap): between batches; from then on every result is by the new
  model id, and the remembered results of the old one are forgotten, so the new model's backlog (archived
  episodes without a result by the new id, old scores kept beside) is caught up, once per (episode, model
  id). Rule for re-announcements: an episode counts as *done* for the aggregator once it has a result by
  any model id; an episode scored only by the previous model is therefore never re-announced because of a
  switch: its new-model score comes from this catch-up, not from announcements.
* **Catalogue**: every result this worker records in its archive also goes to the catalogue sink (if any).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import msgspec

from socnav_stream.archive import EpisodeRef, ScoreStore
from socnav_stream.errors import ContextError, InvalidId, SocnavError, UnknownContextError, UnreadableFileError
from socnav_stream.features.fast import ParsedEpisode, parse_episode, plain_episode, plain_json
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.spec.reading import parse_json_bytes, parse_trajectory
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, decode, encode
from socnav_stream.wire.messages import EpisodeClosed, ErrorRecord, ScoreResult
from socnav_stream.worker.assign import Assignment, Rendezvous

log = logging.getLogger("socnav.worker")
ANNOUNCEMENT_MAX_BYTES = 64 << 20  # announcements may carry the trajectory inline
EpisodeId = tuple[str, str, str]


@dataclass
class _Job:
    eid: EpisodeId
    msg: EpisodeClosed | None  # None for catch-up jobs and for remembered ones not decoded (yet)
    source: str  # "announce", "catch-up" or "takeover"
    owner: str = ""
    since: float = 0.0  # monotonic time it was queued or remembered
    raw: bytes | None = None  # a remembered announcement of another worker, undecoded (None: too big to keep)
    ref: EpisodeRef | None = None
    inline: ParsedEpisode | bytes | None = None  # the announcement's inline trajectory: decoded, or its JSON bytes
    decoded: Any = None  # what the one-pass decode built: freed with the job, after its result is published
    received: float | None = None  # monotonic time the announcement was received (for `timings_ms`)
    decode_ms: float = 0.0  # time its decode took (header and inline trajectory)
    wait_ms: float | None = None  # from `received` to the start of its scoring

    @property
    def size(self) -> int:
        return len(self.raw) if self.raw is not None else 0


class _Inline(msgspec.Struct):
    trajectory: msgspec.Raw = msgspec.Raw(b"null")


_SPLIT = msgspec.json.Decoder(_Inline)


def split_inline(payload: bytes) -> tuple[bytes, bytes | None]:
    """Cut an announcement's inline trajectory out without parsing it.

    Returns (the announcement with `"trajectory": null`, the trajectory's JSON bytes or None). The header
    is then validated by the wire model, and the trajectory goes straight to the bytes → arrays reader,
    so no pydantic object is built per frame. Anything unusual returns the payload unchanged.
    """
    try:
        data = bytes(_SPLIT.decode(payload).trajectory)
    except (msgspec.DecodeError, RecursionError):  # msgspec.ValidationError is a DecodeError
        return payload, None  # malformed (or nested too deeply): the wire model's decode says why
    at = payload.find(data)
    if data == b"null" or at < 0 or payload.find(data, at + 1) >= 0:
        return payload, None
    return payload[:at] + b"null" + payload[at + len(data):], data


_HEADER_FIELDS = tuple(n for n in EpisodeClosed.model_fields if n != "trajectory")
assert all(f.alias is None for f in EpisodeClosed.model_fields.values())  # the JSON keys are the field names
_NO_RAW = msgspec.Raw(b"")
_Announcement = msgspec.defstruct(
    "_Announcement", [(n, msgspec.Raw, _NO_RAW) for n in (*_HEADER_FIELDS, "trajectory")], gc=False)
_ANNOUNCEMENT = msgspec.json.Decoder(_Announcement)


def read_announcement(payload: bytes) -> tuple[bytes, ParsedEpisode, Any] | None:
    """Decode an announcement with an inline trajectory: (its header as JSON without the trajectory, for
    the wire model; the trajectory's arrays; the decoded header struct, which the caller may keep to free
    later), or None to take the general path (`split_inline`, then the wire model and `parse_episode`):
    no inline trajectory, or anything the fast reader defers (the general path then gives every error
    message).

    One msgspec pass finds the header fields and the trajectory as raw JSON (no object per value); the
    trajectory's bytes then go to the fast reader (`plain_episode`: the compiled tier, else the msgspec
    one), so the arrays are exactly the ones `parse_episode` builds from them, and no pydantic object is
    built per frame. A BOM or bytes the reader is unsure of (`plain_json`, once, over the whole
    announcement) take the general path."""
    plain = plain_json(payload)
    if plain is None or len(plain) != len(payload):  # a BOM: the general path says what the wire model says
        return None
    try:
        ann = _ANNOUNCEMENT.decode(payload)
    except (msgspec.DecodeError, RecursionError):
        return None
    trajectory = bytes(ann.trajectory)
    if trajectory in (b"", b"null"):
        return None
    episode = plain_episode(trajectory)  # cut out of bytes plain_json passed: not checked twice
    if episode is None:
        return None
    parts = [b'"%s":%s' % (n.encode(), bytes(raw)) for n in _HEADER_FIELDS if (raw := getattr(ann, n)) != _NO_RAW]
    return b"{" + b",".join(parts) + b"}", episode, ann


class _Unavailable(SocnavError):
    """The trajectory could not be obtained now (transient: a later announcement retries)."""


def worker_reason(exc: SocnavError) -> str:
    """A failure reason phrased for a service's output (no CLI options to try; they mean nothing there)."""
    if isinstance(exc, UnknownContextError):
        near = "; ".join(repr(s) for s in exc.nearest[:3]) or "none"
        return f"context {exc.context!r} is not in the worker's context table (nearest known: {near})"
    text = str(exc)
    if isinstance(exc, ContextError) and text.startswith("no context"):
        return ("no context: the task carried neither a context nor context values, and the trajectory has no "
                "context_description")
    if isinstance(exc, ContextError) and "needs a context table" in text:
        return text.split(" needs ", 1)[0] + " cannot be resolved: the worker has no context table or quantiser"
    return " ".join(w for w in text.split() if not w.startswith("--"))  # never advise options


class ScoringCore:
    """Scores closed episodes exactly once; Zenoh-free (see the module docstring).

    scorer: the SN26 scorer (its model id must be a valid id: it names score records).
    publish: `publish(key, payload)` for score results and error records.
    ident: this worker's id (in results and error records).
    fetch: `fetch(fleet, robot, episode) -> trajectory JSON bytes | None` (e.g. the aggregator's trajectory
        queryable, with a short timeout); None: inline or archive only.
    scores: the score store of this worker's own archive (checked before scoring, written after), or None.
    assign: who owns which episode (default: a `Rendezvous` of this worker alone).
    wanted: filter on (fleet, robot, episode) for catch-up (e.g. the service's key expressions).
    clock: wall clock (seconds since the epoch) for `scored_at`.
    monotonic: monotonic clock for ages and the join grace.
    max_batch: most episodes per `score_many` call.
    remember: results (and seen scores) remembered for duplicates.
    pending_limit, pending_bytes: bounds on remembered episodes of other workers (count; inline bytes kept).
    pending_ttl: seconds such an episode is remembered.
    catch_up_min_age: catch-up skips episodes whose trajectory file is younger (their announcement is due).
    catalogue: optional `catalogue.sink.CatalogueSink`: results are recorded in it, catch-up reads it.
    catch_up_limit: most catalogue rows read per catch-up (`more_to_catch_up` tells when the limit was hit
        and something was found: then the service scans again as soon as the backlog is scored).
    """

    def __init__(self, scorer: Scorer, publish: Callable[[str, bytes], Any], *, ident: str,
                 fetch: Callable[[str, str, str], bytes | None] | None = None, scores: ScoreStore | None = None,
                 assign: Assignment | None = None, wanted: Callable[[str, str, str], bool] | None = None,
                 clock: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic,
                 max_batch: int = 32, remember: int = 10000, pending_limit: int = 10000,
                 pending_bytes: int = 64 << 20, pending_ttl: float = 600.0, catch_up_min_age: float = 2.0,
                 catalogue: Any = None, catch_up_limit: int = 200) -> None:
        self.scorer = scorer
        self.model_id = keys.check_id(scorer.info.model_id, "model id")
        self.publish = publish
        self.ident = keys.check_id(ident, "worker id")
        self.fetch = fetch
        self.scores = scores
        self.layout = scores.layout if scores is not None else None
        self.assign: Assignment = assign if assign is not None else Rendezvous(self.ident, join_grace=0.0,
                                                                              clock=monotonic)
        self.wanted = wanted or (lambda f, r, e: True)
        self.clock = clock
        self.monotonic = monotonic
        self.max_batch = max(1, max_batch)
        self.remember = remember
        self.pending_limit = pending_limit
        self.pending_bytes = pending_bytes
        self.pending_ttl = pending_ttl
        self.catch_up_min_age = catch_up_min_age
        self.catalogue = catalogue
        self.catch_up_limit = catch_up_limit
        self.more_to_catch_up = False
        self._rows_read = 0
        self.queue: deque[_Job] = deque()  # mine, to score now (announced, taken over)
        self.backlog: deque[_Job] = deque()  # mine, from catch-up: scored after `queue`, a few batches a call
        self.deferred: deque[_Job] = deque()  # mine, held until the join grace is over
        self.pending: OrderedDict[EpisodeId, _Job] = OrderedDict()  # other live workers'
        self.done: OrderedDict[EpisodeId, bytes] = OrderedDict()  # results for this model, as published
        self._queued: set[EpisodeId] = set()
        self._archived: set[EpisodeRef] = set()  # refs known to have a record (catch-up skips them)
        self._pending_size = 0
        self.last_lag: float | None = None
        self.counters: dict[str, int] = dict.fromkeys(
            ("scored", "failed", "unavailable", "duplicates", "republished", "other_shard", "caught_up",
             "taken_over", "scored_elsewhere", "malformed", "pending_dropped", "model_switches"), 0)
        self._last_warning = 0.0

    # ------------------------------------------------------------------ inputs

    def offer(self, key: str, payload: bytes, received: float | None = None) -> str:
        """Take one announcement (raw bytes as received on `key`); returns what was decided:
        "queued", "deferred", "other", "duplicate" or "malformed".
        received: its reception time on the `monotonic` clock, if known (results then give the time from
        reception to the start of scoring as ``timings_ms["wait"]``).

        The owner is chosen from the key's (validated) ids, so only the owner decodes the body; another
        worker keeps the raw bytes (bounded) in case it has to take the episode over."""
        try:
            eid = self._key_ids(key)
        except (Rejection, InvalidId) as exc:
            return self._malformed(key, exc)
        owner = self.assign.owner(*eid)
        mine = owner == self.ident
        if self._duplicate(eid, republish=mine):  # only the owner answers a repeated announcement
            return "duplicate"
        if not mine:
            self.counters["other_shard"] += 1
            if self.assign.failover:
                self._remember_pending(_Job(eid, None, "announce", owner, self.monotonic(), raw=payload))
            return "other"
        t0 = time.perf_counter()
        decoded = self._decode(key, eid, payload)
        if decoded is None:
            return "malformed"
        keep = decoded[2] if len(self.queue) < self.max_batch else None  # freed later only in a short queue
        return self._enqueue(_Job(eid, decoded[0], "announce", owner, self.monotonic(), inline=decoded[1],
                                  decoded=keep, received=received,
                                  decode_ms=(time.perf_counter() - t0) * 1e3))

    def _decode(self, key: str, eid: EpisodeId, payload: bytes) \
            -> tuple[EpisodeClosed, ParsedEpisode | bytes | None, Any] | None:
        try:
            if len(payload) > ANNOUNCEMENT_MAX_BYTES:
                raise Rejection("", f"announcement of {len(payload)} bytes exceeds {ANNOUNCEMENT_MAX_BYTES}",
                                "oversize")
            fused = read_announcement(payload)
            decoded = None
            try:
                if fused is not None:
                    head, inline, decoded = fused
                else:
                    head, inline = split_inline(payload)
                msg = decode(EpisodeClosed, head, ANNOUNCEMENT_MAX_BYTES)
            except Rejection:
                if fused is None:
                    raise
                head, inline = split_inline(payload)  # the general path words the header's rejection
                msg = decode(EpisodeClosed, head, ANNOUNCEMENT_MAX_BYTES)
            if (msg.fleet, msg.robot, msg.episode) != eid:
                raise Rejection("episode", f"the body names {msg.fleet}/{msg.robot}/{msg.episode}, the key "
                                           f"{'/'.join(eid)}", "bad-key")
        except Rejection as exc:
            self._malformed(key, exc)
            return None
        return msg, inline, decoded

    def _malformed(self, key: str, exc: Exception) -> str:
        self.counters["malformed"] += 1
        self._warn(f"ignored an announcement on {key[:200]!r}: {exc}")
        return "malformed"

    def seen_score(self, key: str, payload: bytes) -> None:
        """A score result published by any worker: the episode is done for that model (never scored again)."""
        try:
            parsed = keys.parse(key)
            if parsed is None or parsed.kind != "score":
                raise Rejection("key", f"unexpected key {key[:200]!r} for a score")
            eid = (keys.check_id(parsed.fleet, "fleet"), keys.check_id(parsed.robot, "robot"),
                   keys.check_id(parsed.episode or "", "episode"))
            if eid in self.done:
                return  # e.g. this worker's own result coming back: nothing to learn, no decode
            res = decode(ScoreResult, payload)
        except (Rejection, InvalidId):
            return  # not ours to police: the aggregator and exporters report malformed results
        if (res.fleet, res.robot, res.episode) != eid or res.model_id != self.model_id or eid in self.done:
            return
        self._done(eid, payload)
        job = self.pending.pop(eid, None)
        if job is not None:
            self._pending_size -= job.size
        for held in self.deferred:
            if held.eid == eid:
                self.counters["scored_elsewhere"] += 1

    def member_alive(self, ident: str) -> None:
        """A worker's liveliness token appeared."""
        self.assign.alive(ident)

    def member_lost(self, ident: str) -> int:
        """A worker's token disappeared: take over its remembered episodes that are now ours; returns how many."""
        if not self.assign.lost(ident):
            return 0
        taken = 0
        for eid, job in list(self.pending.items()):
            owner = self.assign.owner(*eid)
            if owner != self.ident:
                job.owner = owner
                continue
            self.pending.pop(eid)
            self._pending_size -= job.size
            if self._duplicate(eid, republish=False):
                continue
            if job.raw is not None:
                decoded = self._decode(keys.closed(*eid), eid, job.raw)
                job.raw = None
                if decoded is None:
                    continue
                job.msg, job.inline, job.decoded = decoded
            job.source, job.owner = "takeover", owner
            self._enqueue(job)
            taken += 1
        if taken:
            self.counters["taken_over"] += taken
            log.info("worker %s left: %s takes over %d of its episode(s)", ident, self.ident, taken)
        return taken

    def catch_up(self) -> int:
        """Queue archived episodes of this worker that have no record for its model; returns how many."""
        if self.scores is None or self.layout is None:
            return 0
        now = self.clock()
        found = 0
        for ref in self._candidates():
            eid = (ref.fleet, ref.robot, ref.episode)
            if ref in self._archived or eid in self.done or eid in self._queued or not self.wanted(*eid):
                continue
            if self.assign.owner(*eid) != self.ident:
                continue
            if self.scores.has(ref, self.model_id, failed=True):
                self._archived.add(ref)
                continue
            if self.catch_up_min_age > 0:
                try:
                    if now - self.layout.trajectory_path(ref).stat().st_mtime < self.catch_up_min_age:
                        continue  # just closed: its announcement is on the way
                except OSError:
                    continue
            if self._enqueue(_Job(eid, None, "catch-up", self.ident, self.monotonic(), ref=ref)) != "duplicate":
                found += 1
        self.counters["caught_up"] += found
        self.more_to_catch_up = found > 0 and self._rows_read >= self.catch_up_limit
        return found

    def _candidates(self) -> Iterator[EpisodeRef]:
        """Archived episodes that may lack a result by this model: from the catalogue when there is one
        (rows of this archive only), else every closed episode of the archive."""
        assert self.layout is not None
        rows = self.catalogue.unscored(self.model_id, limit=self.catch_up_limit) if self.catalogue else None
        self._rows_read = len(rows) if rows is not None else 0
        if rows is None:
            yield from self.layout.iter_closed()
            return
        root = str(self.layout.root.resolve())
        for row in rows:
            if row.archive_root and row.archive_root != root:
                continue
            try:
                ref = self.layout.ref(row.fleet, row.robot, row.day, row.episode) if row.day else \
                    self.layout.find(row.fleet, row.robot, row.episode)
            except (SocnavError, ValueError):
                continue
            if ref is not None:
                yield ref

    def switch(self, scorer: Scorer) -> str:
        """Score with `scorer` from now on (call between batches); returns the previous model id.

        Jobs not scored yet stay queued (they get the new model); results remembered for the old model are
        forgotten, so duplicates are judged per (episode, new model id) from now on."""
        model_id = keys.check_id(scorer.info.model_id, "model id")
        old = self.model_id
        self.scorer, self.model_id = scorer, model_id
        self.done.clear()
        self._archived.clear()
        self.counters["model_switches"] += 1
        log.info("%s: switched model %s -> %s", self.ident, old, model_id)
        return old

    def expire(self) -> None:
        """Forget remembered episodes of other workers older than `pending_ttl`."""
        limit = self.monotonic() - self.pending_ttl
        while self.pending:
            job = next(iter(self.pending.values()))
            if job.since > limit:
                break
            self.pending.popitem(last=False)
            self._pending_size -= job.size
            self.counters["pending_dropped"] += 1

    # ------------------------------------------------------------------ scoring

    def run(self, backlog_batches: int = 1) -> int:
        """Score every queued live job and up to `backlog_batches` batches of catch-up jobs (held jobs join
        once the grace is over); returns how many results were published."""
        if self.deferred and self.assign.settled():
            while self.deferred:
                job = self.deferred.popleft()
                self._queued.discard(job.eid)
                if not self._duplicate(job.eid, republish=False):
                    self._queued.add(job.eid)
                    (self.backlog if job.source == "catch-up" else self.queue).append(job)
        published = 0
        while self.queue or (self.backlog and backlog_batches > 0):
            source = self.queue if self.queue else self.backlog
            if source is self.backlog:
                backlog_batches -= 1
            batch: list[_Job] = []
            while source and len(batch) < self.max_batch:
                job = source.popleft()
                self._queued.discard(job.eid)
                if not self._duplicate(job.eid, republish=job.source == "announce"):
                    batch.append(job)
            if batch:
                published += self._score(batch)
        return published

    @property
    def waiting(self) -> int:
        """Jobs of this worker not yet scored (queued, held or in the catch-up backlog)."""
        return len(self.queue) + len(self.deferred) + len(self.backlog)

    def _score(self, batch: list[_Job]) -> int:
        t0 = time.perf_counter()
        started = self.monotonic()
        for job in batch:
            if job.received is not None:
                job.wait_ms = (started - job.received) * 1e3
        todo: list[tuple[_Job, Any, Any]] = []
        published = 0
        for job in batch:
            try:
                traj = self._trajectory(job)
                values = getattr(traj, "context_values", None) or (job.msg.context_values if job.msg else None)
            except _Unavailable as exc:
                self.counters["unavailable"] += 1
                self._error(job.eid, str(exc))
                continue
            except SocnavError as exc:
                published += self._result(job, self._failure(job, f"trajectory is invalid: {exc}"),
                                          {"prepare": (time.perf_counter() - t0) * 1e3})
                continue
            try:
                ctx = self.scorer.resolve(traj, [float(v) for v in values] if values else None)
            except SocnavError as exc:
                published += self._result(job, self._failure(job, worker_reason(exc)),
                                          {"prepare": (time.perf_counter() - t0) * 1e3})
                continue
            todo.append((job, traj, ctx))
        if not todo:
            return published
        t1 = time.perf_counter()
        results = self.scorer.score_many([(traj, ctx) for _, traj, ctx in todo], names=[j.eid[2] for j, _, _ in todo])
        t2 = time.perf_counter()
        timings = {"prepare": (t1 - t0) * 1e3 / len(todo), "score_batch": (t2 - t1) * 1e3, "batch": float(len(todo))}
        unrecorded: list[tuple[_Job, ScoreResult]] = []  # every result of the batch goes out before any record
        for (job, _, _), res in zip(todo, results, strict=True):
            msg = job.msg
            out = ScoreResult(
                fleet=job.eid[0], robot=job.eid[1], episode=job.eid[2], model_id=self.model_id, flavour=res.flavour,
                training_data=res.training_data, feature_mode=res.feature_mode, score=res.value,
                error=worker_reason(SocnavError(res.error)) if res.error else None, steps=res.steps,
                context=res.context.as_dict() if res.context else None,
                metrics={k: (v if v == v and abs(v) != float("inf") else None) for k, v in res.metrics.items()},
                reason=msg.reason if msg else "", closed_at=msg.closed_at if msg else 0.0,
                scored_at=self.clock(), worker=self.ident)
            published += self._result(job, out, timings, unrecorded)
        for job, out in unrecorded:
            self._record(job, out)
        return published

    def _failure(self, job: _Job, reason: str) -> ScoreResult:
        info = self.scorer.info
        msg = job.msg
        return ScoreResult(fleet=job.eid[0], robot=job.eid[1], episode=job.eid[2], model_id=self.model_id,
                           flavour=info.flavour, training_data=info.training_data, feature_mode=info.feature_mode,
                           error=reason, reason=msg.reason if msg else "", closed_at=msg.closed_at if msg else 0.0,
                           scored_at=self.clock(), worker=self.ident)

    def _result(self, job: _Job, out: ScoreResult, timings: dict[str, float],
                unrecorded: list[tuple[_Job, ScoreResult]] | None = None) -> int:
        """Publish one result (a score at once, before any bookkeeping), then record it in the archive and
        the catalogue, or append it to `unrecorded` for the caller to record."""
        out.timings_ms = dict(timings)
        if job.decode_ms:
            out.timings_ms["decode"] = job.decode_ms
        if job.wait_ms is not None:
            out.timings_ms["wait"] = job.wait_ms
        payload = encode(out)
        eid = job.eid
        if out.score is not None:
            self.publish(keys.score(*eid), payload)
        self._done(eid, payload)
        if out.score is None:
            self.counters["failed"] += 1
            self._error(eid, out.error or "no score")
            self.publish(keys.score(*eid), payload)  # after the error record, as always
        else:
            self.counters["scored"] += 1
            log.info("scored %s/%s/%s: %.3f (%s, %s)", *eid, out.score, self.model_id, job.source)
        if out.closed_at:
            self.last_lag = out.scored_at - out.closed_at
        if unrecorded is None:
            self._record(job, out)
        else:
            unrecorded.append((job, out))
        return 1

    def _record(self, job: _Job, out: ScoreResult) -> None:
        record = out.model_dump(mode="json", exclude_none=True)
        if self.catalogue is not None:
            self.catalogue.score(record)
        if self.scores is None:
            return
        ref = job.ref or self._find(job.eid)
        if ref is None:
            return
        try:
            self.scores.record(ref, record)
            self._archived.add(ref)
        except (OSError, SocnavError) as exc:
            self._warn(f"could not record the score of {ref.name} in the archive: {exc}")

    # ------------------------------------------------------------------ trajectories

    def _trajectory(self, job: _Job) -> Any:
        msg = job.msg
        if isinstance(job.inline, ParsedEpisode):
            return job.inline  # decoded with the announcement
        if job.inline is not None:
            return parse_episode(job.inline, "/".join(job.eid))  # bytes → arrays, no per-frame objects
        if msg is not None and msg.trajectory is not None:
            return self._parse(msg.trajectory, copy=False)  # the dict is ours: no copy
        raw = self._from_archive(job)
        if raw is None and self.fetch is not None:
            try:
                raw = self.fetch(*job.eid)
            except Exception as exc:  # a fetch is I/O: any failure is "not available now"
                log.debug("fetch of %s failed: %s", "/".join(job.eid), exc)
                raw = None
        if raw is None:
            raise _Unavailable(f"trajectory of {'/'.join(job.eid)} is not available (not inline, not in this "
                               "worker's archive, and no reply to the trajectory query)")
        try:
            data = parse_json_bytes(raw, "trajectory")
        except UnreadableFileError as exc:
            raise SocnavError(str(exc)) from None
        return self._parse(data, copy=False)

    @staticmethod
    def _parse(data: Any, copy: bool) -> Any:
        traj, issues = parse_trajectory(data, copy_input=copy)
        if traj is None:
            errors = "; ".join(i.format() for i in issues if i.severity == "error")[:500]
            raise SocnavError(errors or "not a SocNav trajectory")
        return traj

    def _find(self, eid: EpisodeId) -> EpisodeRef | None:
        if self.layout is None:
            return None
        try:
            return self.layout.find(*eid)
        except (OSError, SocnavError):
            return None

    def _from_archive(self, job: _Job) -> bytes | None:
        """The trajectory JSON from this worker's own archive root, only if its resolved path lies inside."""
        if self.layout is None:
            return None
        ref = job.ref or self._find(job.eid)
        if ref is None:
            return None
        job.ref = ref
        try:
            path = self.layout.trajectory_path(ref).resolve(strict=True)
            if not path.is_relative_to(self.layout.root.resolve()) or not path.is_file():
                return None
            return path.read_bytes()
        except OSError:
            return None

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def _key_ids(key: str) -> EpisodeId:
        parsed = keys.parse(key)
        if parsed is None or parsed.kind != "closed" or parsed.episode is None:
            raise Rejection("key", "not an announcement key")
        return (keys.check_id(parsed.fleet, "fleet"), keys.check_id(parsed.robot, "robot"),
                keys.check_id(parsed.episode, "episode"))

    def _duplicate(self, eid: EpisodeId, republish: bool = True) -> bool:
        """Already done (here, seen from another worker, or in the archive): re-publish the result."""
        if eid in self._queued:
            self.counters["duplicates"] += 1
            return True
        payload = self.done.get(eid)
        if payload is None and self.scores is not None:
            ref = self._find(eid)
            rec = self.scores.get(ref).get(self.model_id) if ref is not None else None
            payload = _encoded(rec) if rec is not None else None
            if payload is not None:
                self._done(eid, payload)
        if payload is None:
            return False
        self.counters["duplicates"] += 1
        if republish:  # the announcer has not got it (or it would not announce again): same bytes again
            self.counters["republished"] += 1
            self.publish(keys.score(*eid), payload)
        return True

    def _done(self, eid: EpisodeId, payload: bytes) -> None:
        self.done[eid] = payload
        self.done.move_to_end(eid)
        while len(self.done) > self.remember:
            self.done.popitem(last=False)

    def _enqueue(self, job: _Job) -> str:
        if job.eid in self._queued:
            self.counters["duplicates"] += 1
            return "duplicate"
        self._queued.add(job.eid)
        if not self.assign.settled():
            self.deferred.append(job)
            return "deferred"
        (self.backlog if job.source == "catch-up" else self.queue).append(job)
        return "queued"

    def _remember_pending(self, job: _Job) -> None:
        if job.size > (1 << 20) or self._pending_size + job.size > self.pending_bytes:
            job.raw = None  # too big to hold for a takeover that may never come: fetch it then
        old = self.pending.pop(job.eid, None)
        if old is not None:
            self._pending_size -= old.size
        self.pending[job.eid] = job
        self._pending_size += job.size
        while len(self.pending) > self.pending_limit:
            _, dropped = self.pending.popitem(last=False)
            self._pending_size -= dropped.size
            self.counters["pending_dropped"] += 1

    def _error(self, eid: EpisodeId, reason: str) -> None:
        self._warn(f"episode {'/'.join(eid)} not scored: {reason}")
        rec = ErrorRecord(fleet=eid[0], robot=eid[1], key=keys.closed(*eid), kind="scoring", reason=reason[:2000],
                          received_at=self.clock(), source=self.ident)
        self.publish(keys.errors(eid[0], eid[1]), encode(rec))

    def _warn(self, text: str) -> None:
        now = self.monotonic()
        if now - self._last_warning >= 1.0:
            self._last_warning = now
            log.warning("%s: %s", self.ident, text)
        else:
            log.debug("%s: %s", self.ident, text)


def _encoded(rec: dict[str, Any]) -> bytes | None:
    """A stored score record as the wire message's bytes, or None if it is not one (another version's)."""
    try:
        return encode(ScoreResult.model_validate(rec))
    except ValueError:
        return None
