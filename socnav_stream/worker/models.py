"""Model hot swap: watch a directory for new or changed SN26 ONNX files and load them off the scoring thread.

`ModelWatcher` polls the directory's ``*.onnx`` files (name, size, mtime) every `interval` seconds (no
inotify dependency). A file is taken once its size and mtime are the same on two polls in a row (so a file
being copied in is not read half-written). It is copied into a private directory under its content hash
(so a file rewritten under the same name is never served from onnxruntime's per-path session cache, and
the copy cannot change under the scorer), loaded into a `Scorer` and validated: metadata (flavour,
features, context order, a valid model id that differs from the active one) and one tiny test inference
giving a finite score in [0, 1]. A valid model goes to `on_ready(scorer, source_path, sha256)`; a broken
one to `on_error(source_path, reason)`, once per version of the file; the active model keeps scoring.
When several files are new at once, the newest (mtime) is taken. At start the newest valid file already
in the directory is loaded (a restarted worker uses the latest deployed model, not its `--model`).
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.errors import InvalidId, ModelError, SocnavError
from socnav_stream.features.names import FEATURE_NAMES
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.wire import keys

log = logging.getLogger("socnav.worker.models")
Stat = tuple[int, int]  # (size, mtime_ns)


def validate(scorer: Scorer, active_model_id: str | None = None) -> None:
    """Raise `ModelError` unless `scorer` has a usable model id (not `active_model_id`) and scores a tiny
    all-zero episode to a finite value in [0, 1]."""
    try:
        model_id = keys.check_id(scorer.info.model_id, "model id")
    except InvalidId as exc:
        raise ModelError(f"{scorer.path}: {exc}") from None
    if active_model_id is not None and model_id == active_model_id:
        raise ModelError(f"{scorer.path}: model id {model_id!r} is the active model's, but the file differs; "
                         "give a new model a new model id (its scores are kept per model id)")
    try:
        out = scorer.infer([np.zeros((3, len(FEATURE_NAMES)), dtype=np.float32)])
    except Exception as exc:  # onnxruntime errors are not SocnavErrors
        raise ModelError(f"{scorer.path}: the test inference failed ({type(exc).__name__}: {exc})") from None
    value = float(out[0]) if len(out) else float("nan")
    if not (0.0 <= value <= 1.0):
        raise ModelError(f"{scorer.path}: the test inference gave {value!r}, not a score in [0, 1]")


class ModelWatcher:
    """Polls `directory` for SN26 models (see the module docstring).

    directory: the model directory (created if missing).
    load: `load(path) -> Scorer` for a copied file (e.g. with the worker's context table and threads).
    on_ready: called with (scorer, source path, sha256) for a valid new model (on the watcher thread).
    on_error: called with (source path, reason) for a broken file.
    active: `active() -> (model id, sha256 or None)` of the model scoring now.
    interval: seconds between polls.
    """

    def __init__(self, directory: str | os.PathLike[str], *, load: Callable[[Path], Scorer],
                 on_ready: Callable[[Scorer, Path, str], Any], on_error: Callable[[Path, str], Any],
                 active: Callable[[], tuple[str, str | None]], interval: float = 1.0) -> None:
        self.directory = Path(directory)
        self.load = load
        self.on_ready = on_ready
        self.on_error = on_error
        self.active = active
        self.interval = interval
        self.seen: dict[str, Stat] = {}  # files handled (loaded, refused or the active one), by name
        self._candidates: dict[str, Stat] = {}  # changed since the last poll: taken when stable
        self._cache = Path(tempfile.mkdtemp(prefix="socnav-models-"))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._first = True
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SocnavError(f"model directory {self.directory}: {exc.strerror or exc}") from None

    def start(self) -> ModelWatcher:
        self._thread = threading.Thread(target=self._run, name="socnav-model-watch", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None
        shutil.rmtree(self._cache, ignore_errors=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll()
            except Exception:  # never let the watcher die: the next poll tries again
                log.exception("model directory poll failed")
            self._stop.wait(self.interval)

    def _scan(self) -> dict[str, Stat]:
        out: dict[str, Stat] = {}
        try:
            entries = list(os.scandir(self.directory))
        except OSError:
            return out
        for e in entries:
            if not e.name.endswith(".onnx") or e.name.startswith("."):
                continue
            try:
                st = e.stat()
            except OSError:
                continue
            if e.is_file():
                out[e.name] = (st.st_size, st.st_mtime_ns)
        return out

    def poll(self) -> bool:
        """One poll; True if a new model was handed to `on_ready`."""
        now = self._scan()
        changed = {n: st for n, st in now.items() if self.seen.get(n) != st}
        stable = {n: st for n, st in changed.items() if self._candidates.get(n) == st}
        self._candidates = {n: st for n, st in changed.items() if n not in stable}
        first, self._first = self._first, False
        if first:
            stable, self._candidates = changed, {}  # at start: what is there is complete
        for gone in [n for n in self.seen if n not in now]:
            del self.seen[gone]
        # newest first: the first valid one wins; older ones in the same poll are marked as seen
        for name, st in sorted(stable.items(), key=lambda kv: kv[1][1], reverse=True):
            self.seen[name] = st
            if self._take(self.directory / name, st, quiet_same=first):
                for other, ost in stable.items():
                    self.seen[other] = ost
                return True
        return False

    def _take(self, path: Path, st: Stat, quiet_same: bool = False) -> bool:
        try:
            data = path.read_bytes()
            after = path.stat()
        except OSError as exc:
            self.on_error(path, f"cannot read {path}: {exc.strerror or exc}")
            return False
        if (after.st_size, after.st_mtime_ns) != st:
            self.seen.pop(path.name, None)  # still being written: next poll
            return False
        digest = hashlib.sha256(data).hexdigest()
        active_id, active_sha = self.active()
        if digest == active_sha:
            return False
        copy = self._cache / f"{digest[:32]}.onnx"
        try:
            if not copy.exists():
                tmp = copy.with_suffix(".tmp")
                tmp.write_bytes(data)
                tmp.replace(copy)
            scorer = self.load(copy)
            validate(scorer, active_id)
        except (SocnavError, OSError) as exc:
            text = str(exc).replace(str(copy), str(path))
            if quiet_same and "is the active model's" in text:
                log.info("model directory: %s holds the active model %s", path, active_id)
                return False
            self.on_error(path, text)
            return False
        scorer.path = path  # for messages: where it came from (the session reads the private copy)
        self.on_ready(scorer, path, digest)
        return True


def file_sha256(path: str | os.PathLike[str]) -> str | None:
    """sha256 of a file, or None if unreadable."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None
