"""JSON Schemas of the file formats and of every wire message, generated from the pydantic models.

`socnav schemas` writes them into `schemas/`; `socnav schemas --check` fails when a checked-in file
differs from what the models generate, so a model change cannot land without its schema.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from socnav_stream.spec.ratings import RaterFile
from socnav_stream.spec.trajectory import Trajectory
from socnav_stream.wire.messages import ALL_MESSAGES


def _schema(model: Any, title: str, description: str) -> Callable[[], dict[str, Any]]:
    def build() -> dict[str, Any]:
        schema = model.model_json_schema()
        schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}
        schema["title"] = title
        schema["description"] = description
        return schema
    return build


SCHEMAS: dict[str, Callable[[], dict[str, Any]]] = {
    "trajectory.schema.json": _schema(
        Trajectory, "SocNav trajectory",
        "One episode in the SocNav dataset format (canonical form written by socnav-stream)."),
    "rater-file.schema.json": _schema(
        RaterFile, "SocNav rater file",
        "One submitted rating questionnaire (original and per-answer-object formats)."),
    **{f"wire/{name}.schema.json": _schema(model, f"socnav wire message: {name}",
                                           (model.__doc__ or name).strip().split("\n")[0])
       for name, model in ALL_MESSAGES.items()},
}


def render(name: str) -> str:
    return json.dumps(SCHEMAS[name](), indent=2, sort_keys=False) + "\n"


def default_dir() -> Path:
    repo = Path(__file__).resolve().parent.parent / "schemas"
    return repo if repo.is_dir() else Path.cwd() / "schemas"


def write_all(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name in SCHEMAS:
        path = directory / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(render(name), encoding="utf-8")
        out.append(path)
    return out


def check_all(directory: Path) -> list[str]:
    """Names of schema files that are missing or stale."""
    stale = []
    for name in SCHEMAS:
        path = directory / name
        if not path.is_file() or path.read_text(encoding="utf-8") != render(name):
            stale.append(name)
    return stale
