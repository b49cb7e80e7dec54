"""Many sessions re-processed at once, on this machine or a cluster, with Dask distributed.

Reconstruction is a function of one session folder and its settings
(:func:`scanner.pipeline.reprocess.reconstruct_files`), so a batch is one Dask
task per session (:func:`process_session`) and Dask does the scheduling: a local
cluster of worker processes by default, or any running scheduler (``dask
scheduler`` / ``dask worker`` on several machines, dask-jobqueue on Slurm or
PBS).  Workers open sessions by path, so every worker must see them under the
same path (a shared filesystem).

Each session's outputs are built in a hidden folder beside their destination
and moved into place file by file; ``batch.json``, written last, says they are
complete and with which settings, so a batch run again skips the sessions done
(a killed batch resumes) and redoes those whose settings, calibration or steps
changed.  A failing session is an outcome with its one-line reason; the others
go on.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import os
import resource
import shutil
import socket
import time
import uuid
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scanner.errors import InputError, TriscanError
from scanner.io.atomic import atomic_write
from scanner.pipeline.job import Job, JobStopped, Progress, Started, Stopped
from scanner.pipeline.models import MeshOptions
from scanner.pipeline.reprocess import ReconstructOptions

if TYPE_CHECKING:
    from distributed import Client

log = logging.getLogger(__name__)

__all__ = ["MARKER", "BatchJob", "BatchOptions", "BatchResult", "SessionOutcome",
           "batch_reconstruct", "process_session"]

MARKER = "batch.json"
"""Written last into a session's output folder: the outputs are complete."""
STEM = "reconstructed"
"""The outputs' file name (as ``triscan reconstruct``'s defaults): ``reconstructed.ply`` ..."""
MESH_FORMATS = ("stl", "obj", "ply")
POLL_S = 0.05
"""How often finished sessions are looked for, s."""
CONNECT_TIMEOUT_S = 10.0
"""How long a scheduler given by address has to answer."""


@dataclass(frozen=True)
class BatchOptions:
    """What every session of a batch gets.

    Attributes
    ----------
    reconstruct : ReconstructOptions
        The settings to change (as ``triscan reconstruct``'s options).
    calibration : Path or None
        One calibration for all sessions; None: each session's own.
    mesh : str or None
        Also a mesh per session in this format (``"stl"``, ``"obj"``, ``"ply"``).
    mesh_options : MeshOptions
        How the meshes are made.
    out_dir : Path or None
        Outputs in ``out_dir/<session folder name>/``; None: in each session folder,
        where ``triscan reconstruct`` writes them.
    force : bool
        Process sessions already done with these settings again.
    """

    reconstruct: ReconstructOptions = field(default_factory=ReconstructOptions)
    calibration: Path | None = None
    mesh: str | None = None
    mesh_options: MeshOptions = field(default_factory=MeshOptions)
    out_dir: Path | None = None
    force: bool = False

    def __post_init__(self) -> None:
        if self.mesh is not None and self.mesh not in MESH_FORMATS:
            raise InputError(f"mesh format {self.mesh!r} is not one of "
                             f"{', '.join(MESH_FORMATS)}")


@dataclass(frozen=True)
class SessionOutcome:
    """What became of one session.

    Attributes
    ----------
    session : str
        The session folder, as given.
    status : str
        ``"done"``, ``"skipped"`` (done before with the same settings), ``"failed"``
        or ``"not run"`` (the batch was stopped first).
    reason : str
        Why it failed (one line), else ``""``.
    points : int
        Points in the cloud.
    faces : int or None
        Triangles in the mesh, when one was asked for.
    cloud : str
        The cloud written (``""`` when none).
    mesh : str
        The mesh written (``""`` when none).
    seconds : float
        Time on the worker, s (0 when skipped).
    worker : str
        ``host:pid`` of the worker process that did it.
    peak_rss_mb : float
        That process's peak resident memory so far, MiB.
    """

    session: str
    status: str
    reason: str = ""
    points: int = 0
    faces: int | None = None
    cloud: str = ""
    mesh: str = ""
    seconds: float = 0.0
    worker: str = ""
    peak_rss_mb: float = 0.0

    @property
    def name(self) -> str:
        """The session folder's name."""
        return Path(self.session).name


@dataclass
class BatchResult:
    """A batch's outcomes, in the order the sessions were given.

    Attributes
    ----------
    outcomes : list of SessionOutcome
    seconds : float
        Wall time of the whole batch, cluster start included, s.
    workers : int
        Dask workers the batch ran on.
    stopped : str or None
        Why the batch ended before every session ran.
    summary : Path or None
        The CSV summary written.
    """

    outcomes: list[SessionOutcome]
    seconds: float
    workers: int
    stopped: str | None = None
    summary: Path | None = None

    def count(self, status: str) -> int:
        """How many sessions have ``status``."""
        return sum(o.status == status for o in self.outcomes)

    @property
    def failures(self) -> list[SessionOutcome]:
        """The sessions that failed."""
        return [o for o in self.outcomes if o.status == "failed"]

    def table(self) -> str:
        """The summary as aligned text: one row per session, then the totals."""
        rows = [("session", "status", "points", "mesh", "time", "note")]
        for o in self.outcomes:
            rows.append((o.name, o.status, f"{o.points:,}" if o.status in ("done", "skipped")
                         else "", "" if o.faces is None else f"{o.faces:,} triangles",
                         f"{o.seconds:.1f} s" if o.status == "done" else "", o.reason))
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        lines = [("  ".join(c.ljust(w) for c, w in zip(r[:5], widths, strict=True))
                  + f"  {r[5]}").rstrip() for r in rows]
        n = len(self.outcomes)
        lines.append(f"{n} session{'s' if n != 1 else ''}: {self.count('done')} done, "
                     f"{self.count('skipped')} skipped (done before), "
                     f"{self.count('failed')} failed"
                     + (f", {self.count('not run')} not run" if self.count("not run") else "")
                     + f"; {sum(o.points for o in self.outcomes):,} points; "
                     + (f"{self.seconds:.1f} s on {self.workers} worker"
                        + ("s" if self.workers != 1 else "") if self.workers
                        else "no cluster needed"))
        return "\n".join(lines)

    def csv_text(self) -> str:
        """The summary as CSV, one row per session."""
        buf = io.StringIO()
        names = ["session", "name", "status", "reason", "points", "faces", "cloud", "mesh",
                 "seconds", "worker", "peak_rss_mb"]
        writer = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
        writer.writeheader()
        for o in self.outcomes:
            row = asdict(o)
            row["name"] = o.name
            row["faces"] = "" if o.faces is None else o.faces
            row["seconds"] = f"{o.seconds:.3f}"
            row["peak_rss_mb"] = f"{o.peak_rss_mb:.1f}"
            writer.writerow(row)
        return buf.getvalue()


def destination(session: str | Path, options: BatchOptions) -> Path:
    """The folder a session's outputs go to."""
    session = Path(session)
    return session if options.out_dir is None else Path(options.out_dir) / session.name


def fingerprint(session: str | Path, options: BatchOptions) -> str:
    """A digest of everything the outputs depend on: the settings, the calibration's bytes,
    the session's description and steps (size and time of ``steps.log``), triscan's
    version.  Raises OSError when a file cannot be read."""
    from importlib.metadata import version

    session = Path(session)
    calibration = options.calibration or session / "calibration.json"
    steps = session / "steps.log"
    st = steps.stat() if steps.exists() else None
    what = {"options": _jsonable(replace(options, out_dir=None, force=False)),
            "calibration": hashlib.sha256(Path(calibration).read_bytes()).hexdigest(),
            "session": hashlib.sha256((session / "session.json").read_bytes()).hexdigest(),
            "steps": None if st is None else [st.st_size, st.st_mtime_ns],
            "version": version("triscan")}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()


def _jsonable(value: Any) -> Any:
    if hasattr(value, "__dataclass_fields__"):
        return {k: _jsonable(v) for k, v in asdict(value).items()}
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value.resolve())
    return value


def finished(session: str | Path, options: BatchOptions) -> SessionOutcome | None:
    """The outcome recorded by an earlier run with the same settings, if its outputs are all
    still there; else None (the session is to be processed)."""
    dest = destination(session, options)
    try:
        done = json.loads((dest / MARKER).read_text())
        if done.get("fingerprint") != fingerprint(session, options):
            return None
        files = [done["cloud"]] + ([done["mesh"]] if done.get("mesh") else [])
        if not all((dest / Path(f).name).is_file() for f in files):
            return None
        return SessionOutcome(str(session), "skipped", points=int(done["points"]),
                              faces=done.get("faces"), cloud=str(dest / done["cloud"]),
                              mesh=str(dest / done["mesh"]) if done.get("mesh") else "")
    except (OSError, ValueError, KeyError, TypeError):
        return None  # no marker, or a damaged one: process it again


def process_session(session: str, options: BatchOptions) -> SessionOutcome:
    """Reconstruct one session as ``triscan reconstruct`` would, writing its outputs
    atomically; the task each Dask worker runs.  Never raises for a bad session: the
    outcome says what was wrong.

    Parameters
    ----------
    session : str
        The session folder (a path every worker sees).
    options : BatchOptions

    Returns
    -------
    SessionOutcome
        ``"done"`` with its figures, or ``"failed"`` with the one-line reason.
    """
    t0 = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        outcome = _process(Path(session), options)
    except TriscanError as exc:
        outcome = SessionOutcome(session, "failed", reason=str(exc))
    except OSError as exc:
        outcome = SessionOutcome(session, "failed", reason=f"{exc.strerror or exc}: "
                                 f"{exc.filename or session}")
    except Exception as exc:  # a bug: reported by name, the batch goes on
        log.exception("session %s", session)
        outcome = SessionOutcome(session, "failed", reason=f"{type(exc).__name__}: {exc}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return replace(outcome, seconds=time.perf_counter() - t0, worker=worker,
                   peak_rss_mb=peak, reason=" ".join(outcome.reason.split()))


def _process(session: Path, options: BatchOptions) -> SessionOutcome:
    from scanner.io.session import read_session
    from scanner.pipeline.models import ModelSettings, ModelSteps
    from scanner.pipeline.plan import Outputs
    from scanner.pipeline.scan_job import reconstruct_files

    read_session(session, steps=False)  # a folder that is no session: its one-line reason
    stamp = fingerprint(session, options)  # before reading: a step added meanwhile redoes it
    dest = destination(session, options)
    dest.mkdir(parents=True, exist_ok=True)
    for old in dest.glob(".batch-*"):  # left by a killed run
        shutil.rmtree(old, ignore_errors=True)
    work = dest / f".batch-{uuid.uuid4().hex}"
    work.mkdir()
    try:
        out = work / f"{STEM}.ply"
        mesh = None if options.mesh is None else work / f"{STEM}.{options.mesh}"
        models = ModelSteps(ModelSettings(mesh=mesh, mesh_options=options.mesh_options), out)
        files = reconstruct_files(session, Outputs(out, out.with_suffix(".png")),
                                  options=options.reconstruct,
                                  calibration=options.calibration, models=models)
        if files.problems:
            raise InputError("; ".join(files.problems))
        written = sorted(p.name for p in work.iterdir())
        for name in written:
            os.replace(work / name, dest / name)
        faces = None if files.mesh is None else len(files.mesh.triangles)
        record = {"fingerprint": stamp, "cloud": out.name,
                  "mesh": "" if mesh is None else mesh.name, "points": len(files.points),
                  "faces": faces, "files": written}
        atomic_write(dest / MARKER, (json.dumps(record, indent=1) + "\n").encode(),
                     "the batch record")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return SessionOutcome(str(session), "done", points=len(files.points), faces=faces,
                          cloud=str(dest / out.name),
                          mesh="" if mesh is None else str(dest / mesh.name))


class BatchJob(Job[BatchResult]):
    """Reconstruct many sessions on a Dask cluster, as an observable job.

    Events: :class:`Started`, a :class:`Progress` per session finished (``phase``
    its name), a :class:`Warned` per failure, :class:`Stopped` when stopped.
    :meth:`pause` holds back sessions not yet started (those running finish);
    :meth:`stop` cancels them.

    Parameters
    ----------
    sessions : sequence of str or Path
        The session folders.
    options : BatchOptions
    workers : int or None
        Worker processes of the local cluster (default: one per core, at most one
        per session).
    scheduler : str or None
        A running Dask scheduler's address (``tcp://host:8786``) instead of a local
        cluster.
    client : distributed.Client or None
        An open client (e.g. of a dask-jobqueue cluster) instead of either.
    summary : Path or None
        Where the CSV summary is written (atomically) when the batch ends.

    Raises
    ------
    InputError
        Two sessions whose outputs would go to one folder; both ``workers`` and
        ``scheduler``; a scheduler that does not answer (from :meth:`run`).
    """

    name = "batch"

    def __init__(self, sessions: Sequence[str | Path], options: BatchOptions | None = None, *,
                 workers: int | None = None, scheduler: str | None = None,
                 client: Client | None = None, summary: Path | None = None) -> None:
        super().__init__()
        self.options = options or BatchOptions()
        self.sessions = [str(s) for s in sessions]
        if not self.sessions:
            raise InputError("no sessions given")
        if sum(x is not None for x in (workers, scheduler, client)) > 1:
            raise InputError("give the local workers, a scheduler address or a client, "
                             "not several")
        if workers is not None and workers < 1:
            raise InputError(f"--workers {workers}: must be at least 1")
        seen: dict[Path, str] = {}
        for s in self.sessions:
            dest = destination(s, self.options).resolve()
            if dest in seen:
                raise InputError(f"sessions {seen[dest]} and {s} would both write to {dest} "
                                 "(give folders with different names)")
            seen[dest] = s
        self.workers, self.scheduler, self.client, self.summary = (workers, scheduler, client,
                                                                   summary)

    def execute(self) -> BatchResult:
        """Run the batch (see the class)."""
        t0 = time.perf_counter()
        outcomes: dict[int, SessionOutcome] = {}
        todo = []
        for i, s in enumerate(self.sessions):
            done = None if self.options.force else finished(s, self.options)
            if done is not None:
                outcomes[i] = done
            else:
                todo.append(i)
        total = len(self.sessions)
        self.emit(Started(total, len(outcomes)))
        if outcomes:  # the sessions done before count as done at once
            self.emit(Progress(len(outcomes), total, 0.0, None, "done before"))
        stopped = None
        workers = 0
        try:
            if todo:
                with _Connection(self.client, self.scheduler, self.workers, len(todo)) as client:
                    workers = len(client.scheduler_info()["workers"])
                    stopped = self._run(client, todo, outcomes, max(workers, 1))
        finally:
            for i in range(total):
                outcomes.setdefault(i, SessionOutcome(self.sessions[i], "not run"))
            result = BatchResult([outcomes[i] for i in range(total)],
                                 time.perf_counter() - t0, workers, stopped)
            if self.summary is not None:
                atomic_write(self.summary, result.csv_text().encode(), "the batch summary")
                result.summary = Path(self.summary)
        if stopped is not None:
            self.emit(Stopped(stopped, True))
        return result

    def _run(self, client: Client, todo: list[int], outcomes: dict[int, SessionOutcome],
             workers: int) -> str | None:
        pending = list(reversed(todo))
        running: dict[Any, int] = {}
        total, first = len(self.sessions), len(outcomes)

        def submit() -> None:
            # Two per worker in flight: workers never idle, and a pause or stop holds
            # back every session not yet handed out.
            while pending and len(running) < 2 * workers and not self.pause_requested:
                i = pending.pop()
                fut = client.submit(process_session, self.sessions[i], self.options,
                                    pure=False, key=f"triscan-session-{i}-{uuid.uuid4().hex}")
                running[fut] = i

        try:
            while running or pending:
                self.checkpoint()  # waits here while paused with nothing in flight
                submit()
                ready = [f for f in running if f.done()]
                if not ready:
                    time.sleep(POLL_S)  # short: a stop or pause is seen at once
                    continue
                for fut in ready:
                    self._collect(fut, running.pop(fut), outcomes, total, first)
        except JobStopped as exc:
            for fut in running:
                fut.cancel()
            return exc.reason
        return None

    def _collect(self, fut: Any, i: int, outcomes: dict[int, SessionOutcome], total: int,
                 first: int) -> None:
        try:
            outcome = fut.result()
        except Exception as exc:  # the worker died (e.g. out of memory) or was lost
            outcome = SessionOutcome(self.sessions[i], "failed",
                                     reason=f"the worker failed: {type(exc).__name__}: {exc}")
        outcomes[i] = outcome
        if outcome.status == "failed":
            reason = outcome.reason
            self.warn(reason if outcome.session in reason else f"{outcome.name}: {reason}")
        done = len(outcomes)
        elapsed, eta = self.timing(done, total, first=first)
        self.emit(Progress(done, total, elapsed, eta, outcome.name))


class _Connection:
    """The Dask client to use, and the local cluster it needs, closed afterwards."""

    def __init__(self, client: Client | None, scheduler: str | None, workers: int | None,
                 sessions: int) -> None:
        self.given, self.scheduler, self.sessions = client, scheduler, sessions
        self.workers = workers
        self.cluster: Any = None
        self.client: Client | None = None

    def __enter__(self) -> Client:
        from distributed import Client, LocalCluster

        if self.given is not None:
            return self.given
        if self.scheduler is not None:
            try:
                self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"--scheduler {self.scheduler}: no Dask scheduler answered "
                                 f"within {CONNECT_TIMEOUT_S:g} s ({exc})") from None
            return self.client
        from distributed.security import Security

        n = self.workers or max(1, min(os.cpu_count() or 1, self.sessions))
        # One thread per worker: a session's own numeric code uses the cores it needs,
        # and processes keep one session's memory from another's.  Mutual TLS with a
        # key made for this batch: the cluster's ports on 127.0.0.1 run code for whoever
        # connects, and another user of this machine must not be able to.
        # Dask's own log (its reconnections and retries, with tracebacks) only with
        # `triscan -v`: what fails reaches the user as a session's outcome.
        level = logging.getLogger().getEffectiveLevel()
        quiet = logging.CRITICAL if level > logging.INFO else level
        logging.getLogger("distributed").setLevel(quiet)
        self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                    host="127.0.0.1", dashboard_address=None,
                                    security=Security.temporary(), protocol="tls",
                                    silence_logs=quiet)
        self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc: object) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def batch_reconstruct(sessions: Sequence[str | Path], options: BatchOptions | None = None, *,
                      workers: int | None = None, scheduler: str | None = None,
                      client: Client | None = None,
                      summary: Path | None = None) -> BatchResult:
    """Reconstruct many sessions on Dask: :class:`BatchJob` run in this thread.

    Examples
    --------
    >>> result = batch_reconstruct(["a.session", "b.session"],
    ...                            BatchOptions(mesh="stl"), workers=2)  # doctest: +SKIP
    >>> print(result.table())  # doctest: +SKIP
    """
    return BatchJob(sessions, options, workers=workers, scheduler=scheduler, client=client,
                    summary=summary).run()
