"""`socnav render`: top-down PNG/GIF/MP4 of .json and .mcap episodes (real matplotlib, Pillow, ffmpeg)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from socnav_stream.cli import main
from socnav_stream.errors import SceneError
from socnav_stream.scene import describe
from socnav_stream.sim.example import example_trajectory

pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")


def robot_centre(rgb: np.ndarray) -> tuple[float, float]:
    """Centroid of the robot's blue (#1f63d9) pixels; the light-blue trail and black text are excluded."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    mask = (b > 170) & (r < 80) & (g > 60) & (g < 140)
    assert mask.sum() > 50, "no robot pixels found"
    ys, xs = np.nonzero(mask)
    return float(xs.mean()), float(ys.mean())


@pytest.fixture
def episode(tmp_path: Path) -> Path:
    traj = example_trajectory(duration=6.0)
    traj["context_description"] = "A delivery robot is navigating in a museum."
    path = tmp_path / "ep.json"
    path.write_text(json.dumps(traj))
    return path


def test_png_of_expected_size_and_not_blank(episode: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ep.png"
    assert main(["render", str(episode), "-o", str(out), "--size", "640x480", "--score", "0.42",
                 "--model", "sn26-demo"]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (480, 640, 3)
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20
    robot_centre(img)
    assert "ep.png: frame 59, 640x480" in capsys.readouterr().err


def test_gif_robot_moves_between_frames(episode: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep.gif"
    assert main(["render", str(episode), "-o", str(out), "--fps", "2", "--size", "400x320"]) == 0
    gif = Image.open(out)
    assert gif.size == (400, 320) and gif.n_frames == 13  # 0, 0.5, ..., 5.5 s and the last frame (5.9 s)
    frames = []
    for i in (0, gif.n_frames - 1):
        gif.seek(i)
        frames.append(np.asarray(gif.convert("RGB")))
    (x0, y0), (x1, y1) = robot_centre(frames[0]), robot_centre(frames[1])
    assert x1 - x0 > 20 and y0 - y1 > 10  # towards the goal at the upper right (image y grows downwards)


def test_mp4(episode: Path, tmp_path: Path) -> None:
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "ep.mp4"
    assert main(["render", str(episode), "-o", str(out), "--fps", "5", "--size", "320x256"]) == 0
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    frames = list(reader)
    assert tuple(meta["size"]) == (320, 256) and len(frames) == 31
    first = np.frombuffer(frames[0], np.uint8).reshape(256, 320, 3)
    last = np.frombuffer(frames[-1], np.uint8).reshape(256, 320, 3)
    assert robot_centre(last)[0] - robot_centre(first)[0] > 10


def test_mcap_input_and_frame_option(tmp_path: Path) -> None:
    from socnav_stream.archive import EpisodeWriter, Layout, ScoreStore

    layout = Layout(tmp_path / "archive")
    ref = layout.claim("fleetA", "r1", "ep7", 1_700_000_000.0)
    traj = example_trajectory(duration=3.0)
    traj["metadata"] = json.dumps({"fleet": "fleetA", "robot": "r1", "episode": "ep7"})
    mcap, _ = EpisodeWriter(layout, ref).close(traj, {"reason": "end"})
    ScoreStore(layout).record(ref, {"fleet": "fleetA", "robot": "r1", "episode": "ep7", "model_id": "sn26-demo",
                                    "score": 0.61, "scored_at": 1.0})
    from socnav_stream.cli._render import archived_score

    assert archived_score(str(mcap)) == (0.61, "sn26-demo")
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    assert main(["render", str(mcap), "-o", str(a), "--frame", "0"]) == 0
    assert main(["render", str(mcap), "-o", str(b), "--frame", "-1"]) == 0
    ca = robot_centre(np.asarray(Image.open(a).convert("RGB")))
    cb = robot_centre(np.asarray(Image.open(b).convert("RGB")))
    assert cb[0] > ca[0] + 10
    assert main(["render", str(mcap), "-o", str(a), "--frame", "999"]) == 1


def test_errors(tmp_path: Path, episode: Path, monkeypatch: pytest.MonkeyPatch,
                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["render", str(episode), "-o", str(tmp_path / "x.bmp")]) == 1
    assert "unknown output format '.bmp'" in capsys.readouterr().err
    with pytest.raises(SceneError, match="no frames"):
        from socnav_stream.scene.render import Renderer

        Renderer(describe({"sequence": [], "walls": []}))
    # without the render extra: one clear line naming what to install
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    assert main(["render", str(episode), "-o", str(tmp_path / "x.png")]) == 1
    assert "pip install 'socnav-stream[render]'" in capsys.readouterr().err
