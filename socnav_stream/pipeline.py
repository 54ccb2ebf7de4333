"""`LocalPipeline`: the one in-process wiring of aggregator + scoring worker (+ exporters), with no router.

Used by `socnav up`, `socnav demo` and tests. The aggregator runs on this process's Zenoh session; the
worker runs, by default, in its own process (`socnav worker`, so scoring never competes with ingest for
this process's GIL), connected to that session through a private Unix socket in a fresh 0700 temporary
directory. If the worker process cannot start (or `worker="thread"`), the worker runs in this process
instead, on the same session.

Stopping: `drain()` closes open episodes (when asked) while the worker still runs and waits until every
announced episode has a score recorded; `stop()` then stops the worker, the exporters and the aggregator
(open episodes stay resumable unless they were closed) and closes the session.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.bus.service import BusService
from socnav_stream.bus.session import open_session
from socnav_stream.catalogue.sink import catalogue_target
from socnav_stream.errors import BusError, SocnavError
from socnav_stream.wire import keys
from socnav_stream.worker.service import WorkerService

log = logging.getLogger("socnav.pipeline")
WORKER_MODES = ("auto", "process", "thread", "none")


class LocalPipeline:
    """Aggregator + worker (+ exporters) as one unit.

    archive: the archive directory.
    scorer: the `Scorer` for an in-process worker (required unless `worker` is "process" or "none"; in
        "auto" mode it is used only if the worker process cannot start). The worker process builds its own
        from `model`, `context_table` and `threads`.
    model, context_table, threads: the worker process's `--model`, `--context-table` and `--threads`.
    key_exprs: what to aggregate and score.
    rules: episode rules of the aggregator.
    aggregator_id, worker_id: service ids.
    worker: "auto" (a process, else in-process), "process", "thread" or "none".
    mode, connect, listen, config_file: the session (default: process-local, no endpoints). With a config
        file (TLS, ACL identities) the worker runs in-process: it would need an identity of its own.
    session: an open session to use instead (its owner closes it; the worker then runs in-process).
    exporters: factories `f(session) -> BusService` started after the aggregator, stopped before it.
    worker_log: where the worker process's stderr goes (None: inherited).
    worker_start_timeout: seconds to wait for the worker process's liveliness token.
    queue_size, on_full: the aggregator's bulk queue capacity and overflow policy.
    opener: opens the session, `opener(mode=, connect=, listen=, config_file=)` (default `open_session`).
    catalogue: the catalogue of the aggregator and the worker (URL, `.sqlite` file or directory; None: the
        SQLite file in the archive root; "none": no catalogue).
    model_dir: a directory the worker watches for new models (hot swap; None: none).
    """

    def __init__(self, archive: str | os.PathLike[str], *, scorer: Any = None, model: str | None = None,
                 context_table: str | None = None, threads: int = 1, key_exprs: Sequence[str] = ("socnav/**",),
                 rules: Rules | None = None, aggregator_id: str | None = None, worker_id: str | None = None,
                 worker: str = "auto", mode: str | None = None, connect: Sequence[str] = (),
                 listen: Sequence[str] = (), config_file: str | None = None, session: Any = None,
                 exporters: Sequence[Callable[[Any], BusService]] = (), worker_log: Any = None,
                 worker_start_timeout: float = 60.0, queue_size: int = 20000, on_full: str = "drop",
                 opener: Callable[..., Any] = open_session, catalogue: str | os.PathLike[str] | None = None,
                 model_dir: str | os.PathLike[str] | None = None) -> None:
        if worker not in WORKER_MODES:
            raise SocnavError(f"worker mode {worker!r} must be one of {', '.join(WORKER_MODES)}")
        auto = worker == "auto"
        if auto:
            worker = "thread" if (config_file or session is not None) else "process"
        if worker == "process" and session is not None:
            raise SocnavError("a worker process needs the pipeline's own session (do not pass session=)")
        self.archive = Path(archive)
        self.scorer = scorer
        self.model, self.context_table, self.threads = model, context_table, threads
        self.key_exprs = tuple(key_exprs)
        self.worker_mode = worker
        self.worker_id = keys.check_id(worker_id or f"worker-{os.getpid()}", "worker id")
        self.worker_log = worker_log
        self.worker_start_timeout = worker_start_timeout
        self._fallback = worker == "process" and scorer is not None
        self._tmp: str | None = None
        self.endpoint: str | None = None
        self._own_session = session is None
        if session is None:
            if worker == "process":
                self._tmp = tempfile.mkdtemp(prefix="socnav-")
                self.endpoint = f"unixsock-stream/{self._tmp}/bus.sock"
                try:  # a client cannot listen; a peer also reaches a router given with connect
                    session = opener(mode="peer", connect=list(connect), listen=[*listen, self.endpoint],
                                     config_file=config_file)
                except BusError as exc:
                    if not (auto and self._fallback):
                        raise
                    log.warning("cannot listen on %s for a worker process (%s); scoring in this process",
                                self.endpoint, exc)
                    self.worker_mode, self.endpoint = "thread", None
            if session is None:
                mode = mode or ("client" if connect and not listen else "peer")
                session = opener(mode=mode, connect=list(connect), listen=list(listen), config_file=config_file)
        self.session = session
        self.catalogue = catalogue_target(catalogue, self.archive)
        self.model_dir = model_dir
        self.aggregator = AggregatorService(session, self.archive, key_exprs=self.key_exprs, rules=rules,
                                            ident=aggregator_id, queue_size=queue_size, on_full=on_full,
                                            catalogue=self.catalogue)
        self.worker: WorkerService | None = None
        self.worker_process: subprocess.Popen[bytes] | None = None
        self._exporter_factories = list(exporters)
        self.exporters: list[BusService] = []
        self._started = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> LocalPipeline:
        """Start the aggregator, then the worker (process or in-process), then the exporters."""
        try:
            self.aggregator.start()
            if self.worker_mode == "process":
                if not self._start_worker_process():
                    if not self._fallback:
                        raise SocnavError("the scoring worker process did not start (see its log above)")
                    log.warning("the scoring worker process did not start; scoring in this process instead")
                    self._start_worker_thread()
            elif self.worker_mode == "thread":
                self._start_worker_thread()
            for make in self._exporter_factories:
                self.exporters.append(make(self.session).start())
        except BaseException:
            self.stop()
            raise
        self._started = True
        return self

    def _start_worker_thread(self) -> None:
        if self.scorer is None:
            raise SocnavError("an in-process worker needs a scorer")
        self.worker = WorkerService(self.session, self.scorer, key_exprs=self.key_exprs, archive=self.archive,
                                    ident=self.worker_id, catalogue=self.catalogue, model_dir=self.model_dir,
                                    context_table=self.scorer.context_table if self.context_table else None).start()

    def worker_command(self) -> list[str]:
        """The `socnav worker` command line of the worker process."""
        assert self.endpoint is not None
        cmd = [sys.executable, "-m", "socnav_stream.cli", "worker", "--connect", self.endpoint, "--mode", "client",
               "--id", self.worker_id, "--archive", str(self.archive), "--threads", str(self.threads),
               "--exit-with-parent", str(os.getpid())]
        for kx in self.key_exprs:
            cmd += ["--keys", kx]
        if self.model:
            cmd += ["--model", str(self.model)]
        if self.context_table:
            cmd += ["--context-table", str(self.context_table)]
        cmd += ["--catalogue", str(self.catalogue) if self.catalogue is not None else "none"]
        if self.model_dir is not None:
            cmd += ["--model-dir", str(self.model_dir)]
        return cmd

    def _start_worker_process(self) -> bool:
        try:
            # its own session: a terminal's Ctrl-C reaches only this process, which drains and then stops it
            self.worker_process = subprocess.Popen(self.worker_command(), stdin=subprocess.DEVNULL,
                                                   stdout=subprocess.DEVNULL, stderr=self.worker_log,
                                                   start_new_session=True)
        except OSError as exc:
            log.warning("cannot start the scoring worker process: %s", exc)
            return False
        deadline = time.monotonic() + self.worker_start_timeout
        token = keys.alive("worker", self.worker_id)
        while time.monotonic() < deadline:
            if self.worker_process.poll() is not None:
                log.warning("the scoring worker process exited with status %s", self.worker_process.returncode)
                self.worker_process = None
                return False
            if self.aggregator.alive_tokens(token, timeout=0.5):
                return True
            time.sleep(0.1)
        log.warning("the scoring worker process did not come up within %.0f s", self.worker_start_timeout)
        self._stop_worker_process()
        return False

    def settled(self) -> bool:
        """True when the aggregator's queues are empty and every announced episode has a recorded score."""
        return self.aggregator.queue_depth() == 0 and not self.aggregator.core.pending and self._worker_alive()

    def _worker_alive(self) -> bool:
        return self.worker is not None or (self.worker_process is not None and self.worker_process.poll() is None) \
            or self.worker_mode == "none"

    def drain(self, close: str | None = None, timeout: float = 60.0) -> bool:
        """Wait until every announced episode is scored and recorded (closing open episodes first with
        reason `close`, if given); True if it settled within `timeout` seconds."""
        deadline = time.monotonic() + timeout
        if close is not None:
            self.aggregator.close_open(close).wait(max(0.0, deadline - time.monotonic()))
        if self.worker_mode == "none" or not self._worker_alive():
            return False
        while time.monotonic() < deadline:
            if self.aggregator.queue_depth() == 0 and not self.aggregator.core.pending:
                return True
            time.sleep(0.1)
        return False

    def stop(self) -> None:
        """Stop the worker, the exporters and the aggregator (in that order), then close the session."""
        if self.worker is not None:
            self.worker.stop()
            self.worker = None
        self._stop_worker_process()
        for exp in reversed(self.exporters):
            try:
                exp.stop()
            except Exception:
                log.exception("stopping exporter %s failed", getattr(exp, "ident", exp))
        self.exporters.clear()
        if self.aggregator.running:
            self.aggregator.stop()
        if self._own_session:
            try:
                self.session.close()
            except Exception:  # already closed
                pass
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def _stop_worker_process(self, timeout: float = 30.0) -> None:
        proc, self.worker_process = self.worker_process, None
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)

    def __enter__(self) -> LocalPipeline:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def describe(self) -> str:
        """One line: where the worker runs."""
        if self.worker_process is not None:
            return f"worker {self.worker_id} in process {self.worker_process.pid}"
        if self.worker is not None:
            return f"worker {self.worker_id} in this process"
        return "no worker"


def exit_with_parent(parent: int, stop: threading.Event, interval: float = 1.0) -> threading.Thread:
    """Set `stop` when process `parent` is gone (a worker started by a pipeline must not outlive it)."""

    def watch() -> None:
        while not stop.wait(interval):
            if os.getppid() != parent:
                stop.set()

    t = threading.Thread(target=watch, name="socnav-parent-watch", daemon=True)
    t.start()
    return t
