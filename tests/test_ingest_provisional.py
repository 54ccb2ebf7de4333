"""The aggregator's provisional deltas, encoded without pydantic: the bytes equal `encode(EpisodeFrames(...))`
of `EpisodeBuilder.frames_from`'s frames, for episodes with people (keypoints), objects, task changes, shape and
drive changes, equal and out-of-order timestamps, stale samples, and deltas cut at any point."""

from __future__ import annotations

import json
import random
from typing import Any

import pytest

from socnav_stream.aggregator.assembly import DEFAULT_SHAPE, EpisodeBuilder, Rules
from socnav_stream.aggregator.provisional import ProvisionalFeed, _Feed
from socnav_stream.wire.codec import decode, decode_stream, encode
from socnav_stream.wire.messages import STREAM_MODELS, EpisodeFrames


def _payload(stream: str, body: dict[str, Any]) -> Any:
    data = json.dumps(body).encode()
    return decode_stream(stream, data) if stream in ("robot", "humans", "objects") else decode(
        STREAM_MODELS[stream], data)


def _episode(seed: int) -> EpisodeBuilder:
    rng = random.Random(seed)
    b = EpisodeBuilder("fa", "r1", "ep-1", Rules())
    if rng.random() < 0.8:
        b.add("env", _payload("env", {"t": 0.0, "walls": [[0, 0, 10, 0], [10.5, 0.25, 10, 10]]}))
    t = 1.0
    for i in range(rng.randint(1, 400)):
        r = rng.random()
        if r < 0.03:
            task = {"t": t, "task_id": f"task-{i}", "x": rng.uniform(-5, 5), "y": 3, "angle": 0.5,
                    "context": "a corridor \"quoted\" é", "context_values": [50, 20.5] + [10.0] * 8}
            if rng.random() < 0.3:
                task = {"t": t, "x": 1, "y": 2}
            b.add("task", _payload("task", task))
        elif r < 0.25:
            people = [{"id": rng.randint(-3, 2**53), "x": rng.uniform(-9, 9), "y": -0.0, "angle": rng.uniform(-3, 3)}
                      for _ in range(rng.randint(0, 4))]
            if people and rng.random() < 0.3:
                people[0]["keypoints"] = [[1, 2, 3], [rng.random(), 5e-300, 6]]
            b.add("humans", _payload("humans", {"t": t - rng.uniform(0, 0.7), "people": people}))
        elif r < 0.35:
            objects = [{"id": rng.randint(0, 9), "type": rng.choice(["chair", "table\u00e9"]), "x": 1, "y": 1.5,
                        "angle": 0, "shape": {"type": "rectangle", "width": 0.4, "length": 0.8}}
                       for _ in range(rng.randint(0, 2))]
            b.add("objects", _payload("objects", {"t": t - rng.uniform(0, 0.7), "objects": objects}))
        else:
            body: dict[str, Any] = {"t": t, "x": rng.uniform(-9, 9), "y": rng.uniform(-9, 9), "angle": 1,
                                    "speed_x": 0.5, "speed_y": 0.0, "speed_a": -0.25}
            if rng.random() < 0.05:
                body["shape"] = {"type": "circle", "width": rng.uniform(0.2, 1), "length": 0.6}
            if rng.random() < 0.05:
                body["drive"] = rng.choice(["differential", "omnidirectional"])
            b.add("robot", _payload("robot", body))
            step = rng.choice([0.0, 0.01, 0.1, 0.3, 1.2, -0.2])  # equal times, out of order, stale people
            t = max(1.0, t + step)
    return b


def _reference(b: EpisodeBuilder, cuts: list[float], sent_at: float) -> list[bytes]:
    """The deltas as the feed built them before (frames_from dicts through the pydantic model)."""
    out, pos, shape, sent = [], 0, DEFAULT_SHAPE.model_dump(), 0
    for cut in cuts:
        frames, pos, shape = b.frames_from(pos, cut, shape)
        if not frames:
            continue
        task, env = b.task, b.env
        msg = EpisodeFrames(fleet=b.fleet, robot=b.robot, episode=b.episode, start=sent, sequence=frames,
                            walls=[list(w) for w in env.walls] if env else [],
                            context=task.context if task else None,
                            context_values=list(task.context_values) if task and task.context_values else None,
                            aggregator="agg-1", sent_at=sent_at)
        sent += len(frames)
        out.append(encode(msg))
    return out


@pytest.mark.parametrize("seed", range(60))
def test_encoded_deltas_are_the_bytes_of_the_pydantic_message(seed):
    b = _episode(seed)
    rng = random.Random(1000 + seed)
    times = list(b.robot_samples.times)
    cuts = sorted(rng.choice(times) + rng.choice([0.0, 1e-9, 0.004]) for _ in range(rng.randint(1, 6))) if times \
        else []
    cuts.append(float("inf"))
    want = _reference(b, cuts, 1.7e9 + 0.125)
    feed, got = _Feed(), []
    for cut in cuts:
        data, count = ProvisionalFeed.encode_frames(b, feed, cut)
        if count:
            from socnav_stream.aggregator.provisional import _ENVELOPE, _envelope

            got.append(_ENVELOPE.encode(_envelope(b, feed.sent, data, b.env, b.task, "agg-1", 1.7e9 + 0.125)))
            feed.sent += count
        else:
            assert data == b"[]"
    assert got == want
    sent = [f for d in got for f in decode(EpisodeFrames, d).sequence]
    assert sent == b.frames()  # together the deltas are the final trajectory's frames
    assert feed.pos == len(times)


def test_the_feed_publishes_the_pydantic_bytes_every_interval():
    b = _episode(3)
    times = list(b.robot_samples.times)
    published: list[tuple[str, bytes]] = []
    feed = ProvisionalFeed(lambda k, v: published.append((k, v)), interval=2.0, source="agg-1", clock=lambda: 5.5)
    end = b.newest
    b.newest = times[0]  # replay the episode's growth: sweep as its newest robot time advances
    cuts = []
    for t in times:
        b.newest = max(b.newest, t)
        before = len(published)
        feed.sweep([b])
        if len(published) > before:
            cuts.append(t - b.rules.reorder_window)
    b.newest = end
    assert published and all(k == "socnav/fa/r1/episodes/ep-1/frames" for k, _ in published)
    assert [v for _, v in published] == _reference(b, cuts, 5.5)
    feed.forget("fa", "r1", "ep-1")
    assert not feed._feeds
