"""The rating app's HTTP surface and the rest of the loop, on real catalogues (SQLite and PostgreSQL):

* security: no token → 403; a token only ever reads and writes its own rater's rows; malformed, oversized,
  mistyped or out-of-range bodies → 422 with a reason and nothing stored;
* `rate export` → `raters quality` / `raters select` / `label` / `split` unchanged; `rate status`;
* `rate queue` strategies and `rate serve --queue` drawing from the queue;
* `rescore` with a second ONNX model: scores by both model ids in the catalogue and the archive, nothing
  scored twice, `socnav ls --model` sees them.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from ratekit import SMALL_DESIGN, build_archive, rater_files

from socnav_stream.archive import Layout, ScoreStore
from socnav_stream.catalogue import Catalogue
from socnav_stream.cli import main
from socnav_stream.rating import RatingService, RatingStore, ServeConfig
from socnav_stream.rating.app import MAX_BODY, create_app

with warnings.catch_warnings():  # starlette's TestClient warns that it prefers httpx2 to httpx
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

MODEL_A, MODEL_B = "model-a", "model-b"


@pytest.fixture(params=["sqlite", "postgresql"])
def rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Path, str | None, RatingStore, TestClient]]:
    """(archive, catalogue URL or None, store, client) for an app with the small control design."""
    root = tmp_path / "archive"
    url = None
    if request.param == "postgresql":
        import psycopg

        server = request.getfixturevalue("pg_server")
        name = f"rate_{os.getpid()}_{abs(hash(str(tmp_path))) % 10**8}"
        with psycopg.connect(server, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        url = server.rsplit("/", 1)[0] + "/" + name
    layout = build_archive(root, 6)
    cat = Catalogue.open(url, archive_root=root) if url else Catalogue.open(root)
    if url:
        cat.rebuild(layout)
    store = RatingStore(cat)
    client = TestClient(create_app(RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN))))
    try:
        yield root, url, store, client
    finally:
        client.close()
        cat.close()


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def onboard(client: TestClient, token: str) -> None:
    h = auth(token)
    assert client.post("/api/consent", headers=h, json={"accept": True}).status_code == 200
    assert client.post("/api/instructions", headers=h, json={"seen": True}).status_code == 200
    r = client.post("/api/demographics", headers=h, json={"country": "ES", "age": 41, "gender": "female"})
    assert r.status_code == 200 and r.json()["page"] == "rating"


def rate(client: TestClient, token: str, position: int, score: float, **extra: Any) -> Any:
    h = auth(token)
    assert client.get(f"/api/item/{position}", headers=h).status_code == 200
    return client.post("/api/answer", headers=h, json={"position": position, "score": score, "time_to_answer": 1.5,
                                                        "replays": 0, "watched": True, **extra})


def test_no_token_is_403(rig: tuple[Path, str | None, RatingStore, TestClient]) -> None:
    _, _, store, client = rig
    (_, token), = store.invite(1)
    assert client.get("/").status_code == 403
    assert client.get("/r/not-a-token").status_code == 403
    assert client.get(f"/r/{token}").status_code == 200
    for method, path in [("get", "/api/state"), ("get", "/api/item/0"), ("post", "/api/consent"),
                         ("post", "/api/answer"), ("post", "/api/demographics"), ("post", "/api/finish"),
                         ("post", "/api/cancel")]:
        for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": token}):
            body = {"json": {"accept": True}} if method == "post" else {}
            r = getattr(client, method)(path, headers=headers, **body)
            assert r.status_code == 403, (path, headers)
    r = client.get("/api/state", headers=auth(token))
    assert r.status_code == 200 and r.headers["content-security-policy"].startswith("default-src 'self'")
    assert r.headers["referrer-policy"] == "no-referrer"


def test_a_token_only_sees_and_changes_its_own_answers(rig: tuple[Path, str | None, RatingStore, TestClient]) -> None:
    _, _, store, client = rig
    (ra, ta), (rb, tb) = store.invite(2)
    onboard(client, ta)
    onboard(client, tb)
    assert rate(client, tb, 0, 0.9).status_code == 200
    # A sees only its own (empty) answer at position 0 and cannot name B anywhere
    item = client.get("/api/item/0", headers=auth(ta)).json()
    assert item["answer"] is None
    assert client.get("/api/state", headers=auth(ta)).json()["scores"] == {}
    r = rate(client, ta, 0, 0.1, rater=rb)
    assert r.status_code == 422 and "rater" in r.json()["error"]
    assert rate(client, ta, 0, 0.1).status_code == 200
    assert {a.rater: a.score for a in store.answers()} == {ra: 0.1, rb: 0.9}
    assert client.get("/api/item/0", headers=auth(tb)).json()["answer"] == 0.9
    # "prev" then a changed answer replaces only one's own, and counts a revision
    assert rate(client, tb, 0, 0.8).status_code == 200
    got = {a.rater: a for a in store.answers()}
    assert got[rb].score == 0.8 and got[rb].revisions == 1 and got[ra].score == 0.1
    # "cancel" wipes one's own answers and demographics only, and the same link starts afresh
    r = client.post("/api/cancel", headers=auth(ta), json={"confirm": True})
    assert r.status_code == 200 and r.json()["page"] == "welcome"
    assert [a.rater for a in store.answers()] == [rb]
    assert store.rater(ra).demographics is None and store.rater(rb).demographics is not None  # type: ignore[union-attr]
    onboard(client, ta)
    assert client.get("/api/state", headers=auth(ta)).json()["next"] == 0


BAD_BODIES: list[tuple[str, bytes, str, str]] = [
    ("not json", b"{nope", "application/json", "not JSON"),
    ("array", b"[1, 2]", "application/json", "object"),
    ("text/plain", b'{"position": 0, "score": 0.5, "watched": true}', "text/plain", "content type"),
    ("missing field", b'{"position": 0, "score": 0.5}', "application/json", "watched"),
    ("extra field", b'{"position": 0, "score": 0.5, "watched": true, "x": 1}', "application/json", "x"),
    ("score > 1", b'{"position": 0, "score": 1.01, "watched": true}', "application/json", "score"),
    ("negative score", b'{"position": 0, "score": -0.2, "watched": true}', "application/json", "score"),
    ("NaN", b'{"position": 0, "score": NaN, "watched": true}', "application/json", "score"),
    ("string score", b'{"position": 0, "score": "0.5", "watched": true}', "application/json", "score"),
    ("bool position", b'{"position": true, "score": 0.5, "watched": true}', "application/json", "position"),
    ("not watched", b'{"position": 0, "score": 0.5, "watched": false}', "application/json", "watched"),
    ("huge time", b'{"position": 0, "score": 0.5, "watched": true, "time_to_answer": 1e9}', "application/json",
     "time_to_answer"),
    ("not open yet", b'{"position": 3, "score": 0.5, "watched": true}', "application/json", "not open"),
    ("outside", b'{"position": 99, "score": 0.5, "watched": true}', "application/json", "outside"),
    ("oversized", b'{"position": 0, "score": 0.5, "watched": true, "pad": "' + b"x" * MAX_BODY + b'"}',
     "application/json", "larger than"),
    ("deep", b"[" * 100_000, "application/json", "larger than"),
]


@pytest.mark.parametrize("rig", ["sqlite"], indirect=True)
def test_malformed_or_oversized_posts_are_422_and_store_nothing(
        rig: tuple[Path, str | None, RatingStore, TestClient]) -> None:
    _, _, store, client = rig
    (rater, token), = store.invite(1)
    onboard(client, token)
    assert client.get("/api/item/0", headers=auth(token)).status_code == 200
    before = store.rater(rater)
    for name, body, ctype, reason in BAD_BODIES:
        r = client.post("/api/answer", headers={**auth(token), "Content-Type": ctype}, content=body)
        assert r.status_code == 422, name
        assert reason.lower() in r.json()["error"].lower(), (name, r.json())
    # a chunked body without Content-Length is limited while it streams
    r = client.post("/api/answer", headers={**auth(token), "Content-Type": "application/json"},
                    content=iter([b'{"pad": "', b"x" * 3000, b"x" * 3000, b'"}']))
    assert r.status_code == 422 and "larger than" in r.json()["error"]
    for body in ({"country": "XX", "age": 30, "gender": "male"}, {"country": "GB", "age": 17, "gender": "male"},
                 {"country": "GB", "age": "30", "gender": "male"}, {"country": "GB", "age": 30, "gender": "robot"}):
        r = client.post("/api/demographics", headers=auth(token), json=body)
        assert r.status_code == 422 and r.json()["error"], body
    assert client.post("/api/consent", headers=auth(token), json={"accept": False}).status_code == 422
    assert client.get("/api/item/abc", headers=auth(token)).status_code == 422
    assert client.get("/api/item/5", headers=auth(token)).status_code == 422  # not open yet
    assert store.answers() == [] and store.rater(rater) == before


def answer_all(client: TestClient, token: str, scores: list[float]) -> None:
    onboard(client, token)
    for q, s in enumerate(scores):
        r = rate(client, token, q, s)
        assert r.status_code == 200, r.json()
    assert r.json()["page"] == "done"


def test_export_feeds_the_rater_file_tools(rig: tuple[Path, str | None, RatingStore, TestClient], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    root, url, store, client = rig
    cat_args = ["--catalogue", url] if url else []
    invited = store.invite(3)
    patterns = [[0.1, 0.8, 0.4, 0.3, 0.6, 0.8, 0.3, 0.5], [0.2, 0.9, 0.5, 0.2, 0.7, 0.9, 0.2, 0.4],
                [0.3, 0.7, 0.3, 0.25, 0.2, 0.75, 0.2, 0.9]]
    for (_, token), scores in zip(invited, patterns, strict=True):
        answer_all(client, token, scores)
    out = tmp_path / "export"
    capsys.readouterr()
    assert main(["rate", "export", "--archive", str(root), *cat_args, "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert len(rep["raters"]) == 3 and rep["answers"] == 24 and not rep["missing"]
    files = rater_files(out)
    f0 = files[0]
    assert set(f0) >= {"answers", "indices", "descriptions", "age", "gender", "country", "ratings"}
    assert f0["answers"] == {str(q): s for q, s in enumerate(patterns[0])} and f0["age"] == "41"
    assert [f0["indices"][q] for q in (1, 3, 5, 6)] == [11, 12, 11, 12]  # the design's control ids
    assert all(r["fleet"] == "fleetA" and r["time_to_answer"] == 1.5 for r in f0["ratings"])

    assert main(["raters", "quality", str(out / "ratings"), "--design", str(out / "design.json"), "--json"]) == 0
    q = json.loads(capsys.readouterr().out)
    assert q["files"] == 3 and all(r["valid"] and not r["design_mismatches"] for r in q["raters"])
    sel = tmp_path / "selected"
    assert main(["raters", "select", str(out / "ratings"), "--design", str(out / "design.json"), "--out", str(sel),
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["valid"] == 3
    lab = tmp_path / "rated_labeled"
    assert main(["label", "--trajectories", str(out / "trajectories"), "--ratings", str(out / "ratings"),
                 "--design", str(out / "design.json"), "--out", str(lab), "--json"]) == 0
    lrep = json.loads(capsys.readouterr().out)
    assert lrep["ratings"] == 24 and lrep["controls"] == 12 and lrep["samples"] == 12
    assert not lrep["missing_trajectories"]
    labelled = [p for p in lab.rglob("*.json") if p.name not in ("trajectory_variants.json", "labelling.json")]
    sample = json.loads(labelled[0].read_text())
    assert 0.0 <= sample["label"] <= 1.0 and sample["context_description"] and sample["sequence"]
    assert main(["split", str(lab), "--seed", "3", "--json"]) == 0
    assert (lab / "train_set.txt").is_file()
    capsys.readouterr()

    assert main(["rate", "status", "--archive", str(root), *cat_args, "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["invited"] == 3 and st["answers"] == 24 and st["valid"] == 3
    assert all(r["finished"] and r["controls"] == 2 and r["repeats"] == 2 for r in st["raters"])
    assert st["kappa_inter_mean"] is not None and all(r["kappa_intra"] is not None for r in st["raters"])
    assert main(["rate", "status", "--archive", str(root), *cat_args]) == 0
    assert "3 rater(s) invited, 24 answer(s)" in capsys.readouterr().out
    # the catalogue knows these episodes are rated (prune --keep-rated)
    assert len(store.cat.rated()) >= 2


@pytest.mark.parametrize("rig", ["sqlite"], indirect=True)
def test_queue_strategies_and_serving_from_the_queue(rig: tuple[Path, str | None, RatingStore, TestClient],
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    root, _, store, _ = rig
    layout = Layout(root)
    scores = ScoreStore(layout)
    values = {"e0": (0.9, 0.1), "e1": (0.52, 0.5), "e2": (0.2, 0.25), "e3": (0.45, 0.9), "e4": (0.7, 0.69)}
    for ref in layout.iter_closed():
        if ref.episode in values:
            for model, v in zip((MODEL_A, MODEL_B), values[ref.episode], strict=True):
                scores.record(ref, {"fleet": ref.fleet, "robot": ref.robot, "episode": ref.episode, "model_id": model,
                                    "flavour": "gru", "training_data": "t", "feature_mode": "reference", "score": v,
                                    "error": None, "steps": 5, "scored_at": 1.0, "worker": "w"})

    def queue(*extra: str) -> list[str]:
        capsys.readouterr()
        assert main(["rate", "queue", "--archive", str(root), "--json", *extra]) == 0
        return [json.loads(line)["episode"].split("/")[-1] for line in capsys.readouterr().out.splitlines()]

    assert queue("--strategy", "uncertain", "--model", MODEL_A, "--size", "3") == ["e1", "e3", "e4"]
    assert queue("--strategy", "low-score", "--model", MODEL_A, "--size", "2") == ["e2", "e3"]
    assert queue("--strategy", "disagreement", "--size", "2") == ["e0", "e3"]
    # coverage: strata (context category, close reason) in turn; the archive alternates end / idle-timeout
    assert queue("--strategy", "coverage", "--size", "6") == ["e0", "e1", "e2", "e3", "e4", "e5"]
    queue("--strategy", "disagreement", "--size", "2")
    service = RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN, use_queue=True))
    assert {r.episode for r in service.pool()} == {"e0", "e3"}
    (rater, _), = store.invite(1)
    got = store.rater(rater)
    assert got is not None
    assert {it.episode[2] for it in service.assignment(got)} <= {"e0", "e3"}


def _model_copy(tmp_path: Path, model_id: str) -> Path:
    import onnx

    from socnav_stream.sn26.scorer import DEFAULT_MODEL

    m = onnx.load(str(DEFAULT_MODEL))
    for p in m.metadata_props:
        if p.key == "socnav.model_id":
            p.value = model_id
    out = tmp_path / f"{model_id}.onnx"
    onnx.save(m, str(out))
    return out


def test_rescore_adds_the_new_model_beside_the_old(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "archive"
    build_archive(root, 5, fleets=("fleetA", "fleetB"), scores={0: {"old-model": 0.4}, 1: {"old-model": 0.6}})
    new = _model_copy(tmp_path, "sn26-new-1")
    capsys.readouterr()
    assert main(["rescore", "--model", str(new), "--archive", str(root), "--fleet", "fleetA", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["model_id"] == "sn26-new-1" and rep["scored"] == 3 and rep["failed"] == 0
    assert main(["rescore", "--model", str(new), "--archive", str(root), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["scored"] == 2 and rep["skipped"] == 3  # fleetB now; fleetA is not scored twice
    assert main(["rescore", "--model", str(new), "--archive", str(root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["scored"] == 0
    with Catalogue.open(root) as cat:
        rows = {r.episode: r for r in cat.query()}
    assert set(rows["e0"].scores) == {"old-model", "sn26-new-1"} and rows["e0"].scores["old-model"]["score"] == 0.4
    assert all(0.0 < r.score("sn26-new-1") < 1.0 for r in rows.values())
    layout = Layout(root)
    assert all(ScoreStore(layout).has(ref, "sn26-new-1") for ref in layout.iter_closed())
    assert main(["ls", str(root), "--model", "old-model", "--json"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 2


def test_rate_serve_command_on_a_real_port(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import socket
    import subprocess
    import sys

    import httpx

    from socnav_stream.testing import wait_until

    root = tmp_path / "archive"
    build_archive(root, 3)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "socnav_stream", "rate", "serve", "--archive", str(root), "--port",
                             str(port), "--count", "8", "--design", str(_small_design(tmp_path))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def up() -> bool:
            try:
                return httpx.get(f"{base}/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                assert proc.poll() is None, proc.communicate()
                return False

        wait_until(up, timeout=30)
        capsys.readouterr()
        assert main(["rate", "invite", "--archive", str(root), "--base-url", base, "--json"]) == 0
        link = json.loads(capsys.readouterr().out)["link"]
        token = link.rsplit("/", 1)[1]
        assert httpx.get(f"{base}/api/state").status_code == 403
        assert httpx.get(link).status_code == 200 and "rating" in httpx.get(link).text.lower()
        r = httpx.post(f"{base}/api/consent", headers={**auth(token), "Content-Type": "application/json"},
                       content=b"x" * (MAX_BODY + 1))
        assert r.status_code == 422 and "larger than" in r.json()["error"]
        assert httpx.get(f"{base}/api/state", headers=auth(token)).json()["page"] == "welcome"
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def _small_design(tmp_path: Path) -> Path:
    path = tmp_path / "design.json"
    path.write_text(json.dumps(SMALL_DESIGN.to_dict()))
    return path
