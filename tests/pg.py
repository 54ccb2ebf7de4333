"""A throwaway PostgreSQL server for tests: `initdb` a cluster in a temporary directory, start it with
`pg_ctl` on a free 127.0.0.1 port (socket in the same directory), stop and delete it at the end.

Uses the Debian `postgresql` package (`.ci/run` installs it when missing). As root, the server runs as
the `postgres` user (initdb refuses root). Missing binaries are a loud failure, never a skip.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def pg_bindir() -> Path | None:
    """The directory holding initdb/pg_ctl/postgres (PATH first, then Debian's /usr/lib/postgresql/*/bin)."""
    found = shutil.which("pg_ctl")
    if found and shutil.which("initdb"):
        return Path(os.path.realpath(found)).parent
    for cand in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if (Path(cand) / "pg_ctl").is_file() and (Path(cand) / "initdb").is_file():
            return Path(cand)
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def postgres_server() -> Iterator[str]:
    """Yield a SQLAlchemy-free URL `postgresql://postgres@127.0.0.1:PORT/postgres` of a fresh server.

    Raises RuntimeError (with the reason) when PostgreSQL is not installed or does not start."""
    bindir = pg_bindir()
    if bindir is None:
        raise RuntimeError("PostgreSQL is not installed (no pg_ctl/initdb on PATH or in /usr/lib/postgresql/*/bin); "
                           "install it with `apt-get install -y postgresql` (.ci/run does this)")
    base = Path(tempfile.mkdtemp(prefix="socnav-pg-"))
    data = base / "data"
    prefix: list[str] = []
    if os.geteuid() == 0:
        import pwd

        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            raise RuntimeError("running as root and there is no `postgres` user to run the server") from None
        os.chown(base, pw.pw_uid, pw.pw_gid)
        prefix = ["runuser", "-u", "postgres", "--"] if shutil.which("runuser") else ["su", "postgres", "-c"]

    def run(cmd: list[str]) -> subprocess.CompletedProcess[str]:
        full = [*prefix, " ".join(cmd)] if prefix[:1] == ["su"] else prefix + cmd
        return subprocess.run(full, capture_output=True, text=True, timeout=120, cwd=base)

    started = False
    try:
        r = run([str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8",
                 "--no-sync"])
        if r.returncode != 0:
            raise RuntimeError(f"initdb failed: {r.stderr.strip() or r.stdout.strip()}")
        for _attempt in range(5):
            port = _free_port()
            opts = f"-p {port} -k {base} -c listen_addresses=127.0.0.1 -c fsync=off"
            r = run([str(bindir / "pg_ctl"), "-D", str(data), "-l", str(base / "log"), "-w", "-t", "60", "-o",
                     f"'{opts}'" if prefix[:1] == ["su"] else opts, "start"])
            if r.returncode == 0:
                started = True
                break
        if not started:
            log = (base / "log").read_text(errors="replace")[-2000:] if (base / "log").exists() else ""
            raise RuntimeError(f"pg_ctl start failed: {r.stderr.strip() or r.stdout.strip()} {log}")
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        if started:
            run([str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"])
        shutil.rmtree(base, ignore_errors=True)
