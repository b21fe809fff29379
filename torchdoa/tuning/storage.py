"""Where optuna studies live: a journal file, or a database with heartbeats; and a
throwaway local PostgreSQL server for tests and benchmarks.

Use a journal file (the default) for one machine: no server, resumable, shared by the
processes on one file system. Use PostgreSQL (``postgresql+psycopg://``) for workers
on several machines, and where a killed worker's running trials must be marked
failed (a journal file has no heartbeat and leaves them RUNNING). SQLite is fine for
one process; not for heavy parallel writes.
"""
import contextlib
import glob
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Iterator, Optional

# Seconds between the heartbeats of a worker's running trials on a database; a trial
# whose worker died is failed after three missed beats (optuna's fail_stale_trials).
HEARTBEAT_S = 10


def open_storage(storage: Optional[str], study: str, heartbeat_s: int = HEARTBEAT_S):
    """An optuna storage: a journal file by default (resumable, shared by processes on
    one file system), or a database URL (``sqlite:///``, ``postgresql+psycopg://``...)
    with heartbeats every ``heartbeat_s`` seconds, so the trials of a killed worker are
    marked failed instead of staying RUNNING (a journal file has no heartbeat)."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    if storage is None:
        storage = f"{study}.journal"
    if "://" not in storage:
        return JournalStorage(JournalFileBackend(str(Path(storage))))
    if storage.split(":", 1)[0].split("+")[0] in ("sqlite", "postgresql", "mysql"):
        with warnings.catch_warnings():  # optuna calls the heartbeat experimental
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.storages.RDBStorage(storage, heartbeat_interval=heartbeat_s,
                                              grace_period=3 * heartbeat_s)
    return optuna.storages.get_storage(storage)


def fail_stale(study) -> None:
    """Mark failed the running trials whose worker stopped beating (optuna calls it
    experimental; it has been stable since 2.9)."""
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


class Heartbeat:
    """Beats for the trials being evaluated from a thread, on a storage that has
    heartbeats (``with Heartbeat(storage) as beat: beat.trials = [...]``)."""

    def __init__(self, storage):
        from optuna.storages._heartbeat import BaseHeartbeat

        self.storage = storage
        self.enabled = (isinstance(storage, BaseHeartbeat)
                        and storage.get_heartbeat_interval() is not None)
        self.trials: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        interval = self.storage.get_heartbeat_interval()
        while not self._stop.wait(interval):
            self.beat()

    def beat(self, trials: Optional[list] = None) -> None:
        """Record a heartbeat for ``trials`` (default: the current ones)."""
        if self.enabled:
            for t in list(self.trials if trials is None else trials):
                self.storage.record_heartbeat(t._trial_id)

    def __enter__(self) -> "Heartbeat":
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self.enabled:
            self._thread.join()


@contextlib.contextmanager
def local_postgres() -> Iterator[str]:
    """A PostgreSQL cluster of the Debian ``postgresql`` package on a unix socket in a
    temporary folder, for as long as the ``with`` lasts: yields its optuna URL
    (database ``optuna``). As root it runs as the ``postgres`` user (initdb refuses
    root). Raises ``FileNotFoundError`` where no server is installed."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb")) or [shutil.which("initdb")]
    if not found[-1]:
        raise FileNotFoundError("no PostgreSQL server: apt-get install postgresql")
    bindir = os.path.dirname(found[-1])
    root = Path(tempfile.mkdtemp(prefix="torchdoa-pg-"))
    as_user = []
    if os.geteuid() == 0:
        shutil.chown(root, "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = root / "data"

    def run(*cmd: str) -> None:
        subprocess.run(as_user + [f"{bindir}/{cmd[0]}", *cmd[1:]], check=True,
                       capture_output=True)

    try:
        run("initdb", "-D", str(data), "-A", "trust", "-U", "postgres")
        run("pg_ctl", "-D", str(data), "-w", "-l", str(root / "log"), "-o",
            f"-k {root} -p {port} -c listen_addresses=''", "start")
        try:
            run("createdb", "-h", str(root), "-p", str(port), "-U", "postgres", "optuna")
            yield f"postgresql+psycopg://postgres@/optuna?host={root}&port={port}"
        finally:
            subprocess.run(as_user + [f"{bindir}/pg_ctl", "-D", str(data), "-m",
                                      "immediate", "stop"], capture_output=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
