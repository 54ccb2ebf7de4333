"""Where every archive file lives: the only code that turns ids into paths and paths back into ids.

    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.mcap.active              open episode (journal)
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.mcap.active.recovering  being recovered after a crash
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.mcap                    closed episode, final
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/<episode>.json                    its SocNav trajectory
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/.scores/<episode>/<model>.json    score records, one per model
    <root>/<fleet>/<robot>/<YYYY-MM-DD>/.rejected/<episode>.json          record of an episode not archived
    <root>/<fleet>/<robot>/.seq.json                                      the robot's last sequence numbers
    <any dir>/<name>.<random hex>.tmp                                     write in progress (temp + rename)

Ids are `wire.keys.check_id` ids: they start with a letter or digit and contain no archive suffix, so
`.scores`, `.rejected`, `.seq.json` and `*.tmp` can never be reached by an id, and a file name maps back to exactly
one id. The day is the UTC date the episode was opened.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import re
import threading
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from socnav_stream.errors import ArchiveError, InvalidId
from socnav_stream.wire.keys import check_id

MCAP_SUFFIX = ".mcap"
ACTIVE_SUFFIX = ".mcap.active"
RECOVERING_SUFFIX = ".mcap.active.recovering"
JSON_SUFFIX = ".json"
SCORES_DIR = ".scores"
REJECTED_DIR = ".rejected"
SEQ_STATE = ".seq.json"
FILE_MODE = 0o644
DIR_MODE = 0o755
MAX_OPEN_FILES = 256
_DAY = re.compile(r"\d{4}-\d{2}-\d{2}")
_KNOWN_ROBOTS = 4096  # per-robot id caches kept by `claim` (least recently used are dropped)


@dataclass(frozen=True, order=True)
class EpisodeRef:
    """One archived (or open) episode: fleet, robot, the UTC day it was opened, and its archive id.

    fleet, robot, episode: validated ids; day: "YYYY-MM-DD"."""

    fleet: str
    robot: str
    day: str
    episode: str

    @property
    def name(self) -> str:
        """`fleet/robot/day/episode`, for messages and listings."""
        return f"{self.fleet}/{self.robot}/{self.day}/{self.episode}"


def day_of(when: float) -> str:
    """The UTC date of a wall-clock time (seconds since the epoch) as YYYY-MM-DD."""
    try:
        return _dt.datetime.fromtimestamp(when, tz=_dt.UTC).strftime("%Y-%m-%d")
    except (OverflowError, OSError, ValueError):
        raise ArchiveError(f"opened_at {when!r} is not a usable wall-clock time", "opened_at") from None


def _valid(value: str, what: str) -> str | None:
    try:
        return check_id(value, what)
    except InvalidId:
        return None


def _dirs(path: Path) -> list[os.DirEntry[str]]:
    """Sub-directories (no symlinks) of `path`, sorted by name; an unreadable directory gives none."""
    try:
        with os.scandir(path) as it:
            return sorted((e for e in it if e.is_dir(follow_symlinks=False)), key=lambda e: e.name)
    except OSError:
        return []


def _files(path: Path) -> list[os.DirEntry[str]]:
    try:
        with os.scandir(path) as it:
            return sorted((e for e in it if e.is_file(follow_symlinks=False)), key=lambda e: e.name)
    except OSError:
        return []


class FdPool:
    """Bounds the file descriptors held by open episode writers: least recently used ones are closed
    (the writer reopens its file for append when it next writes).

    limit: the most descriptors held at once."""

    def __init__(self, limit: int = MAX_OPEN_FILES) -> None:
        if limit < 1:
            raise ArchiveError(f"max_open_files must be at least 1, not {limit}", "max_open_files")
        self.limit = limit
        self._open: OrderedDict[int, object] = OrderedDict()
        self._lock = threading.Lock()
        self.reopened = 0

    def touch(self, owner: object) -> None:
        """`owner` (which has `suspend()`) is using its descriptor; may suspend the least recently used."""
        victims = []
        with self._lock:
            key = id(owner)
            if key in self._open:
                self._open.move_to_end(key)
                return
            self._open[key] = owner
            while len(self._open) > self.limit:
                victims.append(self._open.popitem(last=False)[1])
        for v in victims:
            v.suspend()  # type: ignore[attr-defined]

    def release(self, owner: object) -> None:
        with self._lock:
            self._open.pop(id(owner), None)

    def __len__(self) -> int:
        return len(self._open)


class Layout:
    """The archive under one root directory.

    root: the archive directory (created when needed); file_mode / dir_mode: the permissions of every
    file and directory the archive creates (set exactly, independent of the umask); max_open_files:
    the most file descriptors open episode writers hold together."""

    def __init__(self, root: str | os.PathLike[str], *, file_mode: int = FILE_MODE, dir_mode: int = DIR_MODE,
                 max_open_files: int = MAX_OPEN_FILES) -> None:
        self.root = Path(root)
        self.file_mode = file_mode
        self.dir_mode = dir_mode
        self.fds = FdPool(max_open_files)
        self._ids: OrderedDict[tuple[str, str], set[str]] = OrderedDict()
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ paths

    def day_dir(self, ref: EpisodeRef) -> Path:
        return self.root / ref.fleet / ref.robot / ref.day

    def mcap_path(self, ref: EpisodeRef) -> Path:
        """The closed episode's MCAP (final, never rewritten)."""
        return self.day_dir(ref) / f"{ref.episode}{MCAP_SUFFIX}"

    def active_path(self, ref: EpisodeRef) -> Path:
        """The open episode's MCAP journal."""
        return self.day_dir(ref) / f"{ref.episode}{ACTIVE_SUFFIX}"

    def recovering_path(self, ref: EpisodeRef) -> Path:
        """Where recovery moves a leftover `.active` file while it rebuilds the episode from it."""
        return self.day_dir(ref) / f"{ref.episode}{RECOVERING_SUFFIX}"

    def trajectory_path(self, ref: EpisodeRef) -> Path:
        """The closed episode's SocNav trajectory JSON."""
        return self.day_dir(ref) / f"{ref.episode}{JSON_SUFFIX}"

    def scores_dir(self, ref: EpisodeRef) -> Path:
        return self.day_dir(ref) / SCORES_DIR / ref.episode

    def score_path(self, ref: EpisodeRef, model_id: str) -> Path:
        """The score record of `ref` by model `model_id` (a checked id)."""
        return self.scores_dir(ref) / f"{check_id(model_id, 'model id')}{JSON_SUFFIX}"

    def rejected_path(self, ref: EpisodeRef) -> Path:
        """A small record of an episode that was not archived as a trajectory (e.g. fewer than 2 frames)."""
        return self.day_dir(ref) / REJECTED_DIR / f"{ref.episode}{JSON_SUFFIX}"

    def seq_state_path(self, fleet: str, robot: str) -> Path:
        """The robot's last sequence numbers per stream and its producer instance, as of its last close (what
        a restarted aggregator needs to count what the robot sent while none ran). Checked ids only."""
        return self.root / check_id(fleet, "fleet") / check_id(robot, "robot") / SEQ_STATE

    def ref(self, fleet: str, robot: str, day: str, episode: str) -> EpisodeRef:
        """An EpisodeRef from parts, each checked (InvalidId / ArchiveError if unusable)."""
        if _DAY.fullmatch(day) is None:
            raise ArchiveError(f"day {day!r} must look like YYYY-MM-DD", "day")
        return EpisodeRef(check_id(fleet, "fleet"), check_id(robot, "robot"), day, check_id(episode, "episode"))

    # ------------------------------------------------------------------ paths back to refs

    def parse(self, path: str | os.PathLike[str]) -> EpisodeRef | None:
        """The episode an archive file belongs to (MCAP, journal, trajectory or score record), else None."""
        p = Path(path)
        try:
            rel = p.relative_to(self.root).parts
        except ValueError:
            try:
                rel = p.resolve().relative_to(self.root.resolve()).parts
            except (ValueError, OSError):
                return None
        if len(rel) == 6 and rel[3] == SCORES_DIR and rel[5].endswith(JSON_SUFFIX):
            if _valid(rel[5][:-len(JSON_SUFFIX)], "model id") is None:
                return None
            episode = rel[4]
        elif len(rel) == 5 and rel[3] == REJECTED_DIR and rel[4].endswith(JSON_SUFFIX):
            episode = rel[4][:-len(JSON_SUFFIX)]
        elif len(rel) == 4:
            name = rel[3]
            for suffix in (RECOVERING_SUFFIX, ACTIVE_SUFFIX, MCAP_SUFFIX, JSON_SUFFIX):
                if name.endswith(suffix):
                    episode = name[:-len(suffix)]
                    break
            else:
                return None
        else:
            return None
        fleet, robot, day = rel[0], rel[1], rel[2]
        if _DAY.fullmatch(day) is None or None in (_valid(fleet, "fleet"), _valid(robot, "robot"),
                                                   _valid(episode, "episode")):
            return None
        return EpisodeRef(fleet, robot, day, episode)

    @classmethod
    def locate(cls, path: str | os.PathLike[str], **kw: int) -> tuple[Layout, EpisodeRef] | None:
        """The archive (and episode) an archive file belongs to, found from the file's own path (e.g. an
        `.mcap` given on the command line), or None if it is not named like an archive file.
        path: the file; kw: Layout options (file_mode, dir_mode, max_open_files)."""
        p = Path(path).absolute()
        for depth in (4, 5, 6):  # <day>/<file>, <day>/.rejected/<file>, <day>/.scores/<episode>/<file>
            if len(p.parents) <= depth - 1:
                break
            layout = cls(p.parents[depth - 1], **kw)
            ref = layout.parse(p)
            if ref is not None:
                return layout, ref
        return None

    def _days(self, fleet: str, robot: str) -> list[str]:
        return [e.name for e in _dirs(self.root / fleet / robot) if _DAY.fullmatch(e.name)]

    def _taken(self, fleet: str, robot: str) -> set[str]:
        """Every episode id that has any file for this robot, on any day."""
        out: set[str] = set()
        base = self.root / fleet / robot
        for day in self._days(fleet, robot):
            for entry in _files(base / day):
                ref = self.parse(base / day / entry.name)
                if ref is not None:
                    out.add(ref.episode)
            for sub in (SCORES_DIR, REJECTED_DIR):
                for entry in (_dirs(base / day / sub) if sub == SCORES_DIR else _files(base / day / sub)):
                    name = entry.name.removesuffix(JSON_SUFFIX)
                    if _valid(name, "episode"):
                        out.add(name)
        return out

    def has_robot(self, fleet: str, robot: str) -> bool:
        """Whether anything of this robot was ever archived here (its directory exists)."""
        if None in (_valid(fleet, "fleet"), _valid(robot, "robot")):
            return False
        return (self.root / fleet / robot).is_dir()

    def find(self, fleet: str, robot: str, episode: str) -> EpisodeRef | None:
        """The episode `episode` of this robot, on whichever day it was opened, if it has any file."""
        if None in (_valid(fleet, "fleet"), _valid(robot, "robot"), _valid(episode, "episode")):
            return None
        for day in reversed(self._days(fleet, robot)):
            ref = EpisodeRef(fleet, robot, day, episode)
            if any(p.exists() for p in (self.mcap_path(ref), self.trajectory_path(ref), self.active_path(ref),
                                        self.recovering_path(ref), self.rejected_path(ref))):
                return ref
        return None

    def committed(self, ref: EpisodeRef) -> bool:
        """Whether `ref` is closed: its trajectory JSON (the commit point of a close) exists. Its MCAP may still
        be the `.active` journal for a moment (phase B of the close) or until the next start finishes it."""
        return self.trajectory_path(ref).is_file()

    def closed_mcap(self, ref: EpisodeRef) -> Path | None:
        """The MCAP to read of a closed episode: the final `.mcap`; for a committed episode whose MCAP is
        still being finished, its journal (`.active`, or `.active.recovering` while recovery finishes it;
        a readable prefix without the scene messages or the attachment: take the trajectory from the
        JSON); None if `ref` is not closed. A rename racing this call is covered by looking again."""
        final = self.mcap_path(ref)
        for _ in range(2):
            if final.is_file():
                return final
            if not self.committed(ref):
                return None
            for journal in (self.active_path(ref), self.recovering_path(ref)):
                if journal.is_file():
                    return journal
        return final if final.is_file() else None

    def iter_closed(self, *, finishing: bool = False) -> Iterator[EpisodeRef]:
        """Closed episodes with a final `.mcap`, sorted by fleet, robot, day, episode. The trajectory JSON
        exists too unless the episode was closed without one. An episode committed moments ago whose MCAP
        is still being finished is listed once it is final, or at once with `finishing=True` (then read it
        through `closed_mcap`)."""
        group: EpisodeRef | None = None
        names: set[str] = set()
        for ref, name in self._walk():  # sorted: an episode's files come together
            if ref != group:
                if group is not None and self._closed_in(group, names, finishing):
                    yield group
                group, names = ref, set()
            names.add(name)
        if group is not None and self._closed_in(group, names, finishing):
            yield group

    @staticmethod
    def _closed_in(ref: EpisodeRef, names: set[str], finishing: bool) -> bool:
        e = ref.episode
        if f"{e}{MCAP_SUFFIX}" in names:
            return True
        return finishing and f"{e}{JSON_SUFFIX}" in names and bool(
            {f"{e}{ACTIVE_SUFFIX}", f"{e}{RECOVERING_SUFFIX}"} & names)

    def iter_active(self) -> Iterator[Path]:
        """Leftover journals: regular files named `<episode>.mcap.active` in a valid fleet/robot/day
        directory. Anything else (a directory of that name, a symlink, a bad id) is skipped."""
        for ref, name in self._walk():
            if name == f"{ref.episode}{ACTIVE_SUFFIX}":
                yield self.active_path(ref)

    def iter_recovering(self) -> Iterator[Path]:
        """Journals a crashed recovery left as `<episode>.mcap.active.recovering` (regular files only)."""
        for ref, name in self._walk():
            if name == f"{ref.episode}{RECOVERING_SUFFIX}":
                yield self.recovering_path(ref)

    def iter_rejected(self) -> Iterator[tuple[EpisodeRef, Path]]:
        """(ref, path) of every not-archived episode's record (`<day>/.rejected/<episode>.json`)."""
        for fleet, robot, day in self._day_dirs():
            folder = day / REJECTED_DIR
            if not folder.is_dir():
                continue
            for entry in sorted(_files(folder), key=lambda e: e.name):
                episode = entry.name[:-len(JSON_SUFFIX)]
                if entry.name.endswith(JSON_SUFFIX) and _valid(episode, "episode") is not None:
                    yield self.ref(fleet, robot, day.name, episode), Path(entry.path)

    def _day_dirs(self) -> Iterator[tuple[str, str, Path]]:
        """(fleet, robot, day directory) of every valid fleet/robot/day directory."""
        for fleet in _dirs(self.root):
            if _valid(fleet.name, "fleet") is None:
                continue
            for robot in _dirs(Path(fleet.path)):
                if _valid(robot.name, "robot") is None:
                    continue
                for day in _dirs(Path(robot.path)):
                    if _DAY.fullmatch(day.name) is not None:
                        yield fleet.name, robot.name, Path(day.path)

    def _walk(self) -> Iterator[tuple[EpisodeRef, str]]:
        for _fleet, _robot, day in self._day_dirs():
            found = [(ref, entry.name) for entry in _files(day) if (ref := self.parse(Path(entry.path))) is not None]
            yield from sorted(found, key=lambda item: (item[0].episode, item[1]))

    # ------------------------------------------------------------------ creating

    def claim(self, fleet: str, robot: str, episode: str, opened_at: float) -> EpisodeRef:
        """Reserve a new episode: creates its empty `.active` journal, never touching existing files.

        If this robot already has files for `episode` (on any day: a robot that counts its runs from 1
        again after a restart), the episode is stored as `<episode>-2`, `<episode>-3`, ... (the first
        free one; the base is shortened so the id stays within 64 characters). The returned ref holds
        the id actually used.
        fleet, robot, episode: ids (checked); opened_at: wall-clock seconds, gives the day directory."""
        check_id(fleet, "fleet"), check_id(robot, "robot"), check_id(episode, "episode")
        day = day_of(opened_at)
        directory = self.root / fleet / robot / day
        self.make_dirs(directory)
        with self._lock:
            key = (fleet, robot)
            taken = self._ids.get(key)
            if taken is None:
                taken = self._taken(fleet, robot)
                self._ids[key] = taken
                while len(self._ids) > _KNOWN_ROBOTS:
                    self._ids.popitem(last=False)
            self._ids.move_to_end(key)
            n = 1
            while True:
                candidate = episode if n == 1 else f"{episode[:64 - len(str(n)) - 1]}-{n}"
                n += 1
                if candidate in taken or _valid(candidate, "episode") is None:
                    continue
                ref = EpisodeRef(fleet, robot, day, candidate)
                try:
                    fd = os.open(self.active_path(ref), os.O_WRONLY | os.O_CREAT | os.O_EXCL, self.file_mode)
                except FileExistsError:
                    taken.add(candidate)
                    continue
                except OSError as exc:
                    raise ArchiveError(f"cannot create {self.active_path(ref)}: {exc.strerror or exc}") from None
                try:
                    os.fchmod(fd, self.file_mode)
                finally:
                    os.close(fd)
                taken.add(candidate)
                return ref

    def make_dirs(self, directory: Path) -> None:
        """Create `directory` and its missing parents with `dir_mode`."""
        if directory.is_dir():
            return
        missing = []
        d = directory
        while not d.exists() and d != d.parent:
            missing.append(d)
            d = d.parent
        for d in reversed(missing):
            try:
                d.mkdir()
            except FileExistsError:
                if not d.is_dir():
                    raise ArchiveError(f"{d} exists and is not a directory") from None
                continue
            except OSError as exc:
                raise ArchiveError(f"cannot create directory {d}: {exc.strerror or exc}") from None
            with contextlib.suppress(OSError):
                os.chmod(d, self.dir_mode)
        if not directory.is_dir():
            raise ArchiveError(f"{directory} exists and is not a directory")

    def write_atomic(self, path: Path, data: bytes, *, fsync: bool = True) -> None:
        """Write `data` to `path` whole or not at all (unique temp file, fsync, rename), with `file_mode`.

        fsync: flush the data to the disk before the rename (False: the OS writes it later; a power cut may
            then leave the previous version or an empty file, which readers must treat as absent)."""
        self.make_dirs(path.parent)
        tmp = path.with_name(f"{path.name}.{os.urandom(6).hex()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, self.file_mode)
        try:
            os.fchmod(fd, self.file_mode)
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            if fsync:
                os.fsync(fd)
            os.close(fd)
            fd = -1
            os.replace(tmp, path)
        except BaseException:
            if fd >= 0:
                os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    def ensure_writable(self) -> None:
        """Raise ArchiveError (one line) unless the root is, or can be made, a writable directory."""
        if self.root.exists() and not self.root.is_dir():
            raise ArchiveError(f"archive {self.root} is not a directory")
        self.make_dirs(self.root)
        probe = self.root / f".probe.{os.urandom(4).hex()}.tmp"
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise ArchiveError(f"archive {self.root} is not writable: {exc.strerror or exc}") from None
