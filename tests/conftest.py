from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
if not SHARED.is_dir():  # CI clones main elsewhere with shared/ beside it
    SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"

EXAMPLE = SHARED / "example_trajectory.json"
CONTEXT_CSV = SHARED / "anthropic_claude_context.csv"
REFERENCE_NPY = SHARED / "example_trajectory.reference-features.npy"
MUSEUM = "A delivery robot is navigating in a museum."


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not EXAMPLE.is_file():
        pytest.skip(f"shared data not found at {SHARED}")
    return SHARED
