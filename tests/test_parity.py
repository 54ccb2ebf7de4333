"""Reference-mode parity on the shared example (SN26_SPEC §J.1) and the published reference matrix."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, REFERENCE_NPY

from socnav_stream import compute_features, load_table, read_trajectory
from socnav_stream.features import compute_steps, episode_arrays
from socnav_stream.features.names import INDEX


@pytest.fixture(scope="module")
def example(shared_data):
    return read_trajectory(EXAMPLE)


@pytest.fixture(scope="module")
def museum(shared_data):
    return load_table(CONTEXT_CSV).lookup(MUSEUM)


def test_example_keeps_84_of_132_frames(example):
    steps = compute_steps(episode_arrays(example))
    assert len(example.sequence) == 132
    assert steps.n == 84
    gaps = np.diff(steps.t)
    # 35 gaps of ~0.1 s and 48 of ~0.2 s (the float-fragile >= of §B.2)
    assert np.sum(np.isclose(gaps, 0.1)) == 35
    assert np.sum(np.isclose(gaps, 0.2)) == 48


def test_matches_reference_matrix(example, museum):
    x = compute_features(example, museum)
    ref = np.load(REFERENCE_NPY)
    assert x.dtype == np.float32 and x.shape == ref.shape == (84, 47)
    assert np.abs(x - ref).max() <= 1e-5


def test_j1_acceptance_checks(example, museum):
    x = compute_features(example, museum)
    assert np.all(x[:, INDEX["wall_exists"]] == 1)
    assert np.all(x[:, INDEX["hum_exists"]] == 1)
    assert x[0, INDEX["speed_x"]] == 0 and x[0, INDEX["speed_y"]] == 0 and x[0, INDEX["speed_a"]] == 0
    assert x[-1, INDEX["step_ratio"]] == 1
    assert x[-1, INDEX["episode_end"]] == 1 and np.all(x[:-1, INDEX["episode_end"]] == 0)
    # the capitalised robot shape type "Circle" was accepted (the reference never checks it)
    assert example.sequence[0].robot.shape.type == "circle"
    # context columns are value / 100
    np.testing.assert_allclose(x[:, 37:], np.tile(np.asarray(museum, dtype=np.float32) / 100, (84, 1)))


def test_clean_mode_differs_and_keeps_all_frames(example, museum):
    clean = compute_steps(episode_arrays(example), "clean")
    assert clean.n == 132
    x = compute_features(example, museum, mode="clean")
    assert x.shape == (132, 47)
    # no +0.1 m offset on the position threshold in clean mode
    assert x[0, INDEX["goal_pos_threshold"]] == pytest.approx(0.03)
