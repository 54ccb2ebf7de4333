"""Worker failover with real processes on 127.0.0.1: rendezvous hashing over live workers' tokens, no
coordinator. A dead worker's episodes are taken by the others, a returning one gets its share again, and
nothing is scored twice. Also: a running worker picks up archived episodes it missed, without a restart."""

from __future__ import annotations

import json
import os
import signal
import time
from collections import Counter
from typing import Any

from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, alive, free_port, listening, spawn_cli, stop_proc

from socnav_stream import load_table
from socnav_stream.archive import EpisodeWriter, Layout, ScoreStore
from socnav_stream.bus import BusService, open_session
from socnav_stream.sn26 import Scorer
from socnav_stream.testing import CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import EpisodeClosed, ScoreResult
from socnav_stream.worker.assign import rendezvous_owner
from socnav_stream.worker.service import WorkerService

CONTEXT = [40.0, 65.0, 35.0, 70.0, 85.0, 35.0, 70.0, 10.0, 5.0, 85.0]


def _trajectory() -> dict[str, Any]:
    data = json.loads(EXAMPLE.read_text())
    data["context_description"] = MUSEUM
    return data


def _announce(session: Any, episode: str, traj: dict[str, Any]) -> None:
    msg = EpisodeClosed(fleet="fa", robot="r1", episode=episode, reason="end", t_start=0.0, t_end=1.0, frames=2,
                        samples={}, trajectory=traj, context_values=CONTEXT, closed_at=time.time())
    publisher = BusService(session, role="aggregator", ident="announcer", publish_status=False, token=False)
    assert publisher.publish(keys.closed("fa", "r1", episode), encode(msg), block=True)  # large: never dropped


def _episodes(prefix: str, owner_set: list[str], n_each: int) -> dict[str, list[str]]:
    """Episode ids, `n_each` owned by each worker of `owner_set` under rendezvous hashing."""
    out: dict[str, list[str]] = {w: [] for w in owner_set}
    i = 0
    while min(len(v) for v in out.values()) < n_each:
        e = f"{prefix}{i}"
        owner = rendezvous_owner(owner_set, "fa", "r1", e)
        if owner is not None and len(out[owner]) < n_each:
            out[owner].append(e)
        i += 1
    return out


def test_dead_worker_episodes_move_to_the_others_and_a_returning_worker_gets_its_share(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = spawn_cli("router", "--listen", ep)
    procs: dict[str, Any] = {}
    scores = CollectingSink()
    logs: list[str] = []
    try:
        wait_until(lambda: listening(port), 30, message=f"the router listening on {ep}")
        hub = open_session(mode="client", connect=[ep])
        sub = hub.declare_subscriber(keys.ALL_SCORES, scores.on_sample)
        names = ["w0", "w1", "w2"]
        for w in names:
            procs[w] = spawn_cli("worker", "--id", w, "--connect", ep)
        for w in names:
            wait_until(lambda w=w: alive(hub, keys.alive("worker", w)), 60, message=f"worker {w}'s token")
        traj = _trajectory()

        # 1. all three alive: each scores its own share
        first = _episodes("a", names, 2)
        for e in [e for es in first.values() for e in es]:
            _announce(hub, e, traj)
        scores.wait_for(lambda s: s.count() == 6, 60, message="6 scores")

        # 2. w2 freezes (its token stays alive), episodes are announced, then it dies: w0/w1 take its share
        os.kill(procs["w2"].pid, signal.SIGSTOP)
        second = _episodes("b", names, 2)
        for e in [e for es in second.values() for e in es]:
            _announce(hub, e, traj)
        scores.wait_for(lambda s: s.count() == 10, 60, message="w0's and w1's own 4 new scores")
        killed = time.monotonic()
        os.killpg(procs["w2"].pid, signal.SIGKILL)
        procs["w2"].wait(10)
        scores.wait_for(lambda s: s.count() == 12, 30, message="w2's 2 episodes taken over")
        takeover = time.monotonic() - killed
        print(f"takeover after kill -9: {takeover:.2f} s")

        # 3. w2 returns: the load splits three ways again
        logs.append(stop_proc(procs.pop("w2")))
        procs["w2"] = spawn_cli("worker", "--id", "w2", "--connect", ep)
        wait_until(lambda: alive(hub, keys.alive("worker", "w2")), 60, message="w2's token again")
        status = CollectingSink()
        ssub = hub.declare_subscriber(keys.ALL_STATUS, status.on_sample)
        status.wait_for(lambda s: {st["id"] for st in s.json(keys.ALL_STATUS) if st.get("shard") == "rendezvous/3"}
                        >= set(names),
                        30, message="every worker counting three live workers")
        third = _episodes("c", names, 2)
        for e in [e for es in third.values() for e in es]:
            _announce(hub, e, traj)
        scores.wait_for(lambda s: s.count() == 18, 60, message="18 scores")
        ssub.undeclare()
        sub.undeclare()
        hub.close()
    finally:
        for p in procs.values():
            try:
                os.kill(p.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            logs.append(stop_proc(p))
        stop_proc(router)
    results = [ScoreResult.model_validate(r) for r in scores.json()]
    per_episode = Counter(r.episode for r in results)
    assert max(per_episode.values()) == 1, per_episode  # nothing scored twice
    worker_of = {r.episode: r.worker for r in results}
    assert all(r.score is not None for r in results)
    for owner, eps in first.items():
        assert {worker_of[e] for e in eps} == {owner}
    for owner, eps in second.items():  # w2's episodes went to their owner among w0 and w1
        expected = [owner if owner != "w2" else rendezvous_owner(["w0", "w1"], "fa", "r1", e) for e in eps]
        assert [worker_of[e] for e in eps] == expected
    for owner, eps in third.items():
        assert {worker_of[e] for e in eps} == {owner}
    assert "Traceback" not in "".join(logs), logs


def test_a_running_worker_picks_up_archived_episodes_it_missed(bus_pair, tmp_path):
    a, b = bus_pair
    layout = Layout(tmp_path / "archive")
    scores = CollectingSink()
    sub = b.declare_subscriber(keys.ALL_SCORES, scores.on_sample)
    scorer = Scorer(context_table=load_table(CONTEXT_CSV))
    worker = WorkerService(a, scorer, archive=layout.root, ident="wk", rescan_interval=0.5).start()
    try:
        status = CollectingSink()
        ssub = b.declare_subscriber(keys.status("worker", "wk"), status.on_sample)
        status.wait_for(lambda s: len(s) >= 1, 20, message="the worker running (its first status)")
        ssub.undeclare()
        traj = json.dumps(_trajectory()).encode()
        refs = []
        for i in range(2):  # archived while the worker runs, never announced (the aggregator died first)
            ref = layout.claim("fa", "r1", f"missed{i}", time.time())
            EpisodeWriter(layout, ref).close(traj, {"reason": "end"})
            refs.append(ref)
        scores.wait_for(lambda s: s.count() == 2, 30, message="both missed episodes scored")
        wait_until(lambda: all(ScoreStore(layout).has(ref, scorer.info.model_id) for ref in refs), 10,
                   message="their score records in the archive")
        caught = worker.counters["caught_up"]
        worker.rescan()  # idempotent: nothing new
        wait_until(lambda: worker.status().counters["caught_up"] == caught and worker._next_scan != 0.0, 10,
                   message="another scan done")
    finally:
        worker.stop()
        sub.undeclare()
    assert sorted(r["episode"] for r in scores.json()) == ["missed0", "missed1"]
    assert worker.counters["caught_up"] == 2 and worker.counters["scored"] == 2


def test_local_pipeline_scores_in_its_own_worker_process_and_drains(tmp_path):
    from socnav_stream.pipeline import LocalPipeline
    from socnav_stream.producer import Producer, replay_trajectory
    from socnav_stream.spec.reading import read_trajectory

    archive = tmp_path / "archive"
    pipe = LocalPipeline(archive, context_table=str(CONTEXT_CSV), worker="process", worker_id="pw",
                         aggregator_id="pa").start()
    scores = CollectingSink()
    try:
        assert pipe.worker_process is not None and pipe.worker is None  # scoring off this process's GIL
        sub = pipe.session.declare_subscriber(keys.ALL_SCORES, scores.on_sample)
        producer = Producer(pipe.session, "fa", "r1")
        traj = read_trajectory(EXAMPLE)
        replay_trajectory(producer, traj, rate=None, task_id="t0", context=MUSEUM)
        replay_trajectory(producer, traj, rate=None, task_id="t1", context=MUSEUM, t_offset=100.0)
        producer.task(3.0, 0.0, task_id="t2", context=MUSEUM, t=300.0)  # a third episode, left open ...
        producer.start(t=300.0)
        for k in range(20):
            producer.robot(0.1 * k, 0.0, 0.0, t=300.0 + 0.1 * k)
        wait_until(lambda: pipe.aggregator.core.open_episodes(), 20, message="the third episode open")
        assert pipe.drain(close="test stopped", timeout=60)  # ... closed by the drain, then scored
        scores.wait_for(lambda s: s.count() == 3, 20, message="three scores")
        producer.close()
        sub.undeclare()
    finally:
        pipe.stop()
    layout = Layout(archive)
    refs = list(layout.iter_closed())
    assert len(refs) == 3 and all(ScoreStore(layout).get(r) for r in refs)
    assert {r["worker"] for r in scores.json()} == {"pw"}
    assert pipe.worker_process is None and not list(archive.rglob("*.active"))


def test_workers_share_the_work_under_the_production_acl(tmp_path):
    """Under deploy/router-prod.json5, workers may watch each other's tokens and the published scores: two
    workers split the announcements by rendezvous hashing and nothing is scored twice."""
    import pytest

    tlskit = pytest.importorskip("tlskit")
    if tlskit.pki_backend() is None:
        pytest.skip("neither the cryptography package nor openssl is available to make certificates")
    pki = tlskit.make_pki(tmp_path / "etc", (*tlskit.IDENTITIES, "worker-2"))
    port = free_port()
    router = tlskit.open_router(tlskit.prod_config_file(pki), f"tls/127.0.0.1:{port}")
    sessions = {i: tlskit.open_client(pki, port, i) for i in ("aggregator-1", "worker-1", "worker-2", "dashboard")}
    scores = CollectingSink()
    scorer = Scorer(context_table=load_table(CONTEXT_CSV))
    workers = []
    try:
        sub = sessions["dashboard"].declare_subscriber(keys.ALL_SCORES, scores.on_sample)
        status = CollectingSink()
        ssub = sessions["dashboard"].declare_subscriber(keys.ALL_STATUS, status.on_sample)
        workers = [WorkerService(sessions[w], scorer, ident=w).start() for w in ("worker-1", "worker-2")]
        status.wait_for(lambda s: {st["id"] for st in s.json(keys.ALL_STATUS) if st.get("shard") == "rendezvous/2"}
                        >= {"worker-1", "worker-2"}, 30, message="both workers seeing each other through the ACL")
        eps = _episodes("acl", ["worker-1", "worker-2"], 2)
        traj = _trajectory()
        for e in [e for es in eps.values() for e in es]:
            _announce(sessions["aggregator-1"], e, traj)
        scores.wait_for(lambda s: s.count() == 4, 60, message="4 scores")
        wait_until(lambda: all(w.counters["scored"] + w.counters["other_shard"] + w.counters["duplicates"] >= 4
                               for w in workers), 20, message="both workers handled every announcement")
        ssub.undeclare()
        sub.undeclare()
    finally:
        for w in workers:
            w.stop()
        for s in sessions.values():
            s.close()
        router.close()
    worker_of = Counter((r["episode"], r["worker"]) for r in scores.json())
    assert max(worker_of.values()) == 1 and len(worker_of) == 4
    for owner, es in eps.items():
        assert {w for (e, w) in worker_of if e in es} == {owner}


def test_workers_of_other_fleets_never_take_a_share(bus_pair):
    """Rendezvous runs within a group (same --keys): a fleet-B worker is never handed fleet-A episodes."""
    a, b = bus_pair
    scores = CollectingSink()
    sub = b.declare_subscriber(keys.ALL_SCORES, scores.on_sample)
    scorer = Scorer(context_table=load_table(CONTEXT_CSV))
    wa = WorkerService(a, scorer, key_exprs=("socnav/fa/**",), ident="wa").start()
    wb = WorkerService(b, scorer, key_exprs=("socnav/fb/**",), ident="wb").start()
    try:
        wait_until(lambda: alive(a, keys.alive("worker", "wb")) and alive(b, keys.alive("worker", "wa")), 20,
                   message="both workers' tokens seen")
        assert wa.group != wb.group
        traj = _trajectory()
        eps = [e for es in _episodes("g", ["wa", "wb"], 2).values() for e in es]  # half would hash to wb
        for e in eps:
            _announce(b, e, traj)
        scores.wait_for(lambda s: s.count() == len(eps), 60, message="every fleet-A episode scored")
    finally:
        wa.stop()
        wb.stop()
        sub.undeclare()
    assert {r["worker"] for r in scores.json()} == {"wa"}
    assert wa.status().shard == "rendezvous/1"
