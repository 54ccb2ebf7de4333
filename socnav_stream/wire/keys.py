"""Every Zenoh key expression of socnav-stream, and the ids that appear in them (ARCHITECTURE §2).

    socnav/<fleet>/<robot>/{robot,humans,objects,task,env,episode}    producer samples
    socnav/<fleet>/<robot>/episodes/<episode>/closed                  aggregator announcement
    socnav/<fleet>/<robot>/episodes/<episode>/score                   worker result
    socnav/<fleet>/<robot>/episodes/<episode>/trajectory              aggregator queryable
    socnav/<fleet>/<robot>/episodes/<episode>/frames                  open episode's new frames (aggregator)
    socnav/<fleet>/<robot>/episodes/<episode>/provisional             provisional score of an open episode
    socnav/<fleet>/<robot>/errors                                     rejected samples
    socnav/@svc/errors                                                rejections whose ids are unusable
    socnav/@svc/<role>/<id>/status                                    periodic service status
    socnav/alive/<role>/...                                           liveliness tokens

Fleet, robot, episode and model ids reach file names and key segments, so `check_id` requires the whole
value to match [A-Za-z0-9][A-Za-z0-9_.-]{0,63} (a trailing newline is refused too) with no "..", no archive
file suffix anywhere in it (`.mcap`, `.active`, `.recovering`, `.json`, `.score.`, `.lock`, `.tmp`, compared
case-insensitively, and no trailing `.score`), and not one of the reserved names: nothing that can escape
a directory or a key chunk, or be mistaken for another archive file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from socnav_stream.errors import InvalidId

ROOT = "socnav"
STREAMS = ("robot", "humans", "objects", "task", "env", "episode")
STREAM_INDEX = {name: i for i, name in enumerate(STREAMS)}
"""Each stream's position in a producer's send vector (`bus.advanced.order_attachment`)."""
ROLES = ("robot", "aggregator", "worker", "exporter")
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
RESERVED = frozenset({"alive", "@svc", "episodes", "errors", "scores", "rejected"})
ARCHIVE_SUFFIXES = (".mcap", ".active", ".recovering", ".json", ".score.", ".lock", ".tmp")
"""File-name parts of the archive (see `socnav_stream.archive`); no id may contain one."""


def check_id(value: str, what: str = "id") -> str:
    """Return `value` if it is a safe id, else raise InvalidId saying what is wrong and why.

    value: the candidate id; what: what it is ("robot", "episode", ...), for the message."""
    if not isinstance(value, str) or _ID.fullmatch(value) is None:
        raise InvalidId(f"{what} {value!r} must match [A-Za-z0-9][A-Za-z0-9_.-]{{0,63}} (it becomes a key "
                        "segment and a file name)")
    if ".." in value:
        raise InvalidId(f"{what} {value!r} must not contain '..'")
    low = value.lower()
    for part in ARCHIVE_SUFFIXES:
        if part in low:
            raise InvalidId(f"{what} {value!r} must not contain {part!r} (an archive file suffix)")
    if low.endswith(".score"):
        raise InvalidId(f"{what} {value!r} must not end in '.score' (an archive file suffix)")
    if low in RESERVED:
        raise InvalidId(f"{what} {value!r} is a reserved name")
    return value


def is_id(value: str) -> bool:
    try:
        check_id(value)
    except InvalidId:
        return False
    return True


def stream(fleet: str, robot: str, name: str) -> str:
    return f"{ROOT}/{fleet}/{robot}/{name}"


def episode_key(fleet: str, robot: str, episode: str, leaf: str) -> str:
    return f"{ROOT}/{fleet}/{robot}/episodes/{episode}/{leaf}"


def closed(fleet: str, robot: str, episode: str) -> str:
    return episode_key(fleet, robot, episode, "closed")


def score(fleet: str, robot: str, episode: str) -> str:
    return episode_key(fleet, robot, episode, "score")


def trajectory(fleet: str, robot: str, episode: str) -> str:
    return episode_key(fleet, robot, episode, "trajectory")


def frames(fleet: str, robot: str, episode: str) -> str:
    return episode_key(fleet, robot, episode, "frames")


def provisional(fleet: str, robot: str, episode: str) -> str:
    return episode_key(fleet, robot, episode, "provisional")


def errors(fleet: str, robot: str) -> str:
    return f"{ROOT}/{fleet}/{robot}/errors"


SERVICE_ERRORS = f"{ROOT}/@svc/errors"


def status(role: str, ident: str) -> str:
    return f"{ROOT}/@svc/{role}/{ident}/status"


def alive(role: str, *ids: str) -> str:
    return "/".join([ROOT, "alive", role, *ids])


ALL_CLOSED = f"{ROOT}/*/*/episodes/*/closed"
ALL_SCORES = f"{ROOT}/*/*/episodes/*/score"
ALL_FRAMES = f"{ROOT}/*/*/episodes/*/frames"
ALL_PROVISIONAL = f"{ROOT}/*/*/episodes/*/provisional"
ALL_ERRORS = f"{ROOT}/*/*/errors"
ALL_STATUS = f"{ROOT}/@svc/*/*/status"


@dataclass(frozen=True)
class ParsedKey:
    """What a received key says: fleet, robot and the stream or episode leaf (ids not yet validated)."""

    fleet: str
    robot: str
    kind: str  # one of STREAMS, "closed", "score", "trajectory", "frames", "provisional", "errors", or ""
    episode: str | None = None


_LEAVES = ("closed", "score", "trajectory", "frames", "provisional")


def parse(key: str) -> ParsedKey | None:
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[1] in ("@svc", "alive"):
        return None
    fleet, robot = parts[1], parts[2]
    if len(parts) == 4:
        return ParsedKey(fleet, robot, parts[3] if parts[3] in (*STREAMS, "errors") else "")
    if len(parts) == 6 and parts[3] == "episodes":
        return ParsedKey(fleet, robot, parts[5] if parts[5] in _LEAVES else "", parts[4])
    return ParsedKey(fleet, robot, "")
