"""Labelling on many cores and machines: workers label chunks, one process writes the dataset.

:func:`autolabel.label.label_sessions` hands its pending chunks to :func:`label_chunks`,
which has them labelled by ``RunSettings.jobs`` workers and yields each chunk's rows as they
arrive, to be written by the caller: the only process that writes the dataset, so that a
dataset written by many workers is as crash-safe and resumable as one written by one.

A worker is this process (``jobs=1``), a process of this machine (spawned, never forked:
JAX cannot be forked) or a Ray actor (``backend="ray"``). Each holds a
:class:`~autolabel.label.ChunkLabeller`, so that its compiled functions stay warm and the
fits of the session it is labelling serve that session's next chunk. A chunk's rows do not
depend on the worker, nor on the order: they equal a serial run's.

Scheduling: the pending chunks of a session, in order, are one piece of work; an idle worker
takes the largest piece nobody has started, and when there is none it takes the back half
of the largest piece another worker is still on, if that half holds at least
``2 × restart_every`` frames (a worker new to a session fits the run its first chunk's
context reaches into again, and builds the session's segmenter) and the session's finger
scale is known (fixed, stored by a resumed run, or estimated by the worker that started the
session and sent with each chunk), so that every chunk of a session uses one scale. So two workers share one
long session as well as two short ones. Each worker has one chunk at a time: its next chunk
is sent as soon as its last one is back.

Threads: XLA's CPU client sizes its thread pool by the cores the process may use when the
client starts. A worker starts it while allowed ``threads`` cores only (then gets every core
back, so that the kernel can still move it), so that ``jobs`` workers of ``threads`` threads
each do not oversubscribe the cores; OpenCV gets the same number of threads.
(``benchmarks/bench_jobs.py`` measures it.)

Failures: a chunk whose input cannot be used (an :class:`~autolabel.errors.AutolabelError`)
stops the run, or with ``continue_on_error`` only its session. A worker that dies (killed,
out of memory, its node gone) is replaced and its chunk redone, ``retries`` times in a
run; after that :class:`WorkerError` stops the run, the chunks written so far kept. Log
records and warnings of a worker are handed to this process's loggers with its chunk.
"""

from __future__ import annotations

import logging
import os
import pickle
import time
import traceback
import uuid
import warnings
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .cache import folder_for_cores, usable_cores
from .errors import AutolabelError

__all__ = ["ChunkStream", "WorkerError", "WorkerSetup", "label_chunks", "plan_workers"]

logger = logging.getLogger(__name__)

#: How long the scheduler waits for a reply before it checks that its workers are alive (s).
_POLL_S = 0.5


class WorkerError(RuntimeError):
    """A worker was lost (killed, out of memory, its node gone) more often than the run replaces workers."""


class _RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker (shown as the cause of the one raised here)."""

    def __str__(self) -> str:
        return "\n" + str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class WorkerSetup:
    """How a worker process sets itself up before it labels (see the module docstring).

    Attributes
    ----------
    threads : cores for XLA's thread pool and OpenCV (``None``: leave them be).
    device : ``"cpu"``, ``"gpu"`` or ``None`` (JAX's default).
    cache_dir : the persistent compilation cache (the caller's), or ``None``.
    cache_min_s : ``jax_persistent_cache_min_compile_time_secs`` with it.
    log_level : the caller's level for ``autolabel`` loggers: records at it and above come back.
    """

    threads: int | None = None
    device: str | None = None
    cache_dir: str | None = None
    cache_min_s: float = 1.0
    log_level: int = logging.WARNING

    @staticmethod
    def here(threads: int | None, device: str | None) -> WorkerSetup:
        """Return the setup that gives a worker this process's compilation cache and log level."""
        import jax

        cache = getattr(jax.config, "jax_compilation_cache_dir", None)
        min_s = float(getattr(jax.config, "jax_persistent_cache_min_compile_time_secs", 1.0))
        return WorkerSetup(threads, device, cache or None, min_s, logging.getLogger("autolabel").getEffectiveLevel())


def set_up_worker(setup: WorkerSetup) -> None:
    """Set up the process of a worker (before anything else in it has used JAX): threads, device, cache, logging."""
    if setup.threads is not None:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, str(setup.threads))
    import jax

    if setup.device == "cpu":
        jax.config.update("jax_platforms", "cpu")
    if setup.cache_dir:
        # autolabel's cache keeps a folder per core count (XLA compiles for its thread pool's size).
        cores = usable_cores() if setup.threads is None else min(setup.threads, usable_cores())
        jax.config.update("jax_compilation_cache_dir", str(folder_for_cores(setup.cache_dir, cores)))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", setup.cache_min_s)
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if setup.threads is not None and allowed is not None and len(allowed) > setup.threads:
        # XLA sizes its CPU thread pool by the cores allowed when its client starts.
        os.sched_setaffinity(0, sorted(allowed)[: setup.threads])
        try:
            jax.devices()
        finally:
            _set_affinity_of_all_threads(allowed)
    if setup.device is not None:
        jax.config.update("jax_default_device", jax.devices(setup.device)[0])
    if setup.threads is not None:
        import cv2

        cv2.setNumThreads(setup.threads)
    logging.getLogger("autolabel").setLevel(setup.log_level)
    from ._progress import _warning_record

    warnings.showwarning = _warning_record


def _set_affinity_of_all_threads(cores) -> None:
    """Allow every thread of this process ``cores``.

    A thread inherits the affinity of the thread that creates it, and ``sched_setaffinity(0)``
    sets the calling thread's alone: the threads XLA started meanwhile would stay on the
    first cores (every worker's on the same ones) if only this thread got them back.
    """
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        threads = [0]
    for tid in threads:
        try:
            os.sched_setaffinity(tid, cores)
        except OSError:  # a thread that ended meanwhile
            pass


# ----------------------------------------------------------------------------- one chunk


@dataclass(frozen=True)
class _Lost:
    """A worker that is gone, and what is known of why."""

    reason: str


@dataclass
class _Reply:
    """A worker's answer for one chunk: its result, or the exception it raised; and its log records."""

    session: int
    chunk: int
    result: Any = None
    error: BaseException | None = None
    traceback: str = ""
    records: list[logging.LogRecord] = field(default_factory=list)


class _Records(logging.Handler):
    def __init__(self):
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        # Picklable: the message formatted here, no arguments or live traceback.
        record = logging.makeLogRecord(record.__dict__)
        if record.exc_info:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        record.msg, record.args, record.exc_info = record.getMessage(), None, None
        self.records.append(record)


def _portable(error: BaseException) -> BaseException:
    """``error`` if it survives pickling, else a ``RuntimeError`` that says what it was."""
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:  # noqa: BLE001 - any exception may fail to pickle in any way
        return RuntimeError(f"{type(error).__name__}: {error}")


def _label_one(labeller, session: int, chunk: int, scale, capture: bool) -> _Reply:
    """Label one chunk; its reply holds the worker's log records (with ``capture``) and any exception, as values.

    ``scale`` is the session's finger scale where it is known (else the worker estimates it).
    """
    handler = _Records()
    root = logging.getLogger()
    if capture:
        root.addHandler(handler)
    try:
        return _Reply(session, chunk, labeller.label(session, chunk, scale), records=handler.records)
    except Exception as e:  # noqa: BLE001 - a failure is a value here; the scheduler decides
        return _Reply(session, chunk, None, _portable(e), traceback.format_exc(), handler.records)
    finally:
        if capture:
            root.removeHandler(handler)


# ----------------------------------------------------------------------------- workers


class _Serial:
    """The one worker is this process: a chunk is labelled when it is sent."""

    kind = "this process"
    asynchronous = False

    def __init__(self, job, device: str | None):
        from .label import ChunkLabeller

        self.labeller, self.device, self.replies = ChunkLabeller(job), device, []

    def start(self, n: int) -> list[int]:
        return [0]

    def submit(self, worker: int, session: int, chunk: int, scale=None) -> None:
        import jax

        if self.device is None:
            reply = _label_one(self.labeller, session, chunk, scale, capture=False)
        else:
            with jax.default_device(jax.devices(self.device)[0]):
                reply = _label_one(self.labeller, session, chunk, scale, capture=False)
        self.replies.append((worker, reply))

    def wait(self) -> list[tuple[int, _Reply | _Lost]]:
        out, self.replies = self.replies, []
        return out

    def replace(self, worker: int) -> int:
        raise AssertionError("this process is never lost")

    def close(self) -> None:
        pass


def _process_main(conn, setup: WorkerSetup) -> None:
    """Run a worker process: set up, receive the job, then label each chunk it is sent until told to stop."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the writer's to handle
    set_up_worker(setup)
    from .label import ChunkLabeller

    labeller = None
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message is None:
            return
        kind, payload = message
        if kind == "job":
            labeller = ChunkLabeller(payload)
        else:
            conn.send(_label_one(labeller, *payload, capture=True))


class _Processes:
    """Workers that are spawned processes of this machine, one pipe each."""

    kind = "processes"
    asynchronous = True

    def __init__(self, job, setup: WorkerSetup):
        import multiprocessing

        self.ctx = multiprocessing.get_context("spawn")
        self.job, self.setup = job, setup
        self.procs: dict[int, Any] = {}
        self.conns: dict[int, Any] = {}
        self.exitcodes: dict[int, int | None] = {}
        self._next = 0

    def _spawn(self) -> int:
        wid, self._next = self._next, self._next + 1
        here, there = self.ctx.Pipe()
        proc = self.ctx.Process(target=_process_main, args=(there, self.setup), name=f"autolabel-worker-{wid}",
                                daemon=True)
        proc.start()
        there.close()
        self.procs[wid], self.conns[wid] = proc, here
        return wid

    def start(self, n: int) -> list[int]:
        workers = [self._spawn() for _ in range(n)]  # all start importing before the first job is sent
        for w in workers:
            self._send(w, ("job", self.job))
        return workers

    def _send(self, worker: int, message) -> None:
        try:
            self.conns[worker].send(message)
        except OSError:
            # The worker has died (a broken pipe): :meth:`wait` reports it lost, with the chunk
            # sent, and the run replaces it or stops as it would have done.
            pass

    def submit(self, worker: int, session: int, chunk: int, scale=None) -> None:
        self._send(worker, ("chunk", (session, chunk, scale)))

    def wait(self) -> list[tuple[int, _Reply | _Lost]]:
        from multiprocessing.connection import wait

        by_handle = {**{c: w for w, c in self.conns.items()}, **{p.sentinel: w for w, p in self.procs.items()}}
        out: list[tuple[int, _Reply | _Lost]] = []
        lost = set()
        for handle in wait(list(by_handle), timeout=_POLL_S):
            w = by_handle[handle]
            if w in lost or w not in self.conns:
                continue
            conn = self.conns[w]
            try:
                while conn.poll():
                    out.append((w, conn.recv()))
            except (EOFError, OSError, pickle.UnpicklingError):
                lost.add(w)
                continue
            if not self.procs[w].is_alive():
                lost.add(w)
        for w in lost:
            self._drop(w)
            out.append((w, _Lost(f"process {w} ended with exit code {self.exitcodes[w]}")))
        return out

    def _drop(self, worker: int) -> None:
        proc, conn = self.procs.pop(worker), self.conns.pop(worker)
        conn.close()
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        self.exitcodes[worker] = proc.exitcode

    def replace(self, worker: int) -> int:
        w = self._spawn()
        self._send(w, ("job", self.job))
        return w

    def close(self) -> None:
        for conn in self.conns.values():
            try:
                conn.send(None)
            except OSError:
                pass
        deadline = time.monotonic() + 10
        for w in list(self.procs):
            self.procs[w].join(max(0.0, deadline - time.monotonic()))
            self._drop(w)


class _RayWorker:
    """The body of a Ray actor: a :class:`~autolabel.label.ChunkLabeller` kept warm between chunks."""

    def __init__(self, setup: WorkerSetup):
        set_up_worker(setup)
        self.labeller = None

    def start(self, job) -> None:
        from .label import ChunkLabeller

        self.labeller = ChunkLabeller(job)

    def label(self, session: int, chunk: int, scale=None) -> _Reply:
        return _label_one(self.labeller, session, chunk, scale, capture=True)


class _Ray:
    """Workers that are Ray actors (one GPU each where the cluster has GPUs)."""

    kind = "Ray actors"
    asynchronous = True

    def __init__(self, job, setup: WorkerSetup, gpu: bool):
        import ray

        self.ray, self.setup, self.gpu = ray, setup, gpu
        self.job_ref = ray.put(job)
        self.actors: dict[int, Any] = {}
        self.calls: dict[Any, int] = {}
        self.prefix = f"autolabel-{uuid.uuid4().hex[:8]}"
        self._next = 0

    def _spawn(self) -> int:
        wid, self._next = self._next, self._next + 1
        actor_class = self.ray.remote(_RayWorker)
        actor = actor_class.options(
            name=f"{self.prefix}-{wid}", num_cpus=self.setup.threads or 1, num_gpus=1 if self.gpu else 0,
            max_restarts=0,
        ).remote(self.setup)
        actor.start.remote(self.job_ref)
        self.actors[wid] = actor
        return wid

    def start(self, n: int) -> list[int]:
        return [self._spawn() for _ in range(n)]

    def submit(self, worker: int, session: int, chunk: int, scale=None) -> None:
        self.calls[self.actors[worker].label.remote(session, chunk, scale)] = worker

    def wait(self) -> list[tuple[int, _Reply | _Lost]]:
        from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError

        ready, _ = self.ray.wait(list(self.calls), num_returns=1, timeout=_POLL_S)
        out: list[tuple[int, _Reply | _Lost]] = []
        for ref in ready:
            worker = self.calls.pop(ref)
            try:
                out.append((worker, self.ray.get(ref)))
            except (RayActorError, ActorDiedError, ActorUnavailableError) as e:
                first = next((line for line in str(e).splitlines() if line.strip()), type(e).__name__)
                out.append((worker, _Lost(f"Ray actor {self.prefix}-{worker}: {first}")))
                self._drop(worker)
        return out

    def _drop(self, worker: int) -> None:
        actor = self.actors.pop(worker, None)
        if actor is not None:
            self.ray.kill(actor, no_restart=True)

    def replace(self, worker: int) -> int:
        return self._spawn()

    def close(self) -> None:
        for w in list(self.actors):
            self._drop(w)


# ----------------------------------------------------------------------------- scheduling


def _pieces(pending: Sequence[tuple[int, int]]) -> list[deque[tuple[int, int]]]:
    """Group the pending chunks into runs of consecutive chunks of one session, largest first."""
    pieces: list[deque[tuple[int, int]]] = []
    for s, c in sorted(pending):
        if pieces and pieces[-1][-1] == (s, c - 1):
            pieces[-1].append((s, c))
        else:
            pieces.append(deque([(s, c)]))
    return sorted(pieces, key=len, reverse=True)


def _min_split_frames(job) -> int:
    return 2 * job.settings.fit.tracking.restart_every


def plan_workers(job, pending: Sequence[tuple[int, int]], jobs: int) -> int:
    """How many of ``jobs`` workers the pending chunks can keep busy (pieces worth splitting counted)."""
    possible = 0
    for piece in _pieces(pending):
        frames = sum(job.chunk_frames(s, c) for s, c in piece)
        possible += max(1, min(len(piece), frames // _min_split_frames(job)))
    return max(1, min(jobs, possible))


class ChunkStream:
    """The chunks of a run, labelled by workers, as they arrive (:func:`label_chunks`).

    Iterate to get each :class:`~autolabel.label.ChunkResult`; use as a context manager (or
    call :meth:`close`) so that the workers stop whatever happens to the caller.

    Attributes
    ----------
    workers : how many workers label (1: this process).
    kind : what they are (``"this process"``, ``"processes"``, ``"Ray actors"``).
    """

    def __init__(self, job, pending: Sequence[tuple[int, int]], run, failures: dict[str, str]):
        self.job, self.run, self.failures = job, run, failures
        self.pieces = _pieces(pending)
        self.scales: dict[int, Any] = dict(job.scales)  # finger scales known so far, by session index
        self._owns_ray = False
        self._pool, self._ids = self._start_pool(pending)
        self.workers = len(self._ids)
        self.kind = self._pool.kind

    def _start_pool(self, pending):
        run, job = self.run, self.job
        if not pending:
            return _Serial(job, run.device), []
        if run.backend == "ray":
            import ray

            if not ray.is_initialized():
                with warnings.catch_warnings():
                    # Ray starts its local processes by fork + exec (subprocess), which JAX's warning cannot tell
                    # from a fork that goes on running Python.
                    warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                    ray.init(address=run.address, logging_level=logging.WARNING, configure_logging=False)
                self._owns_ray = True
            resources = ray.cluster_resources()
            gpu = run.device == "gpu" or (run.device is None and resources.get("GPU", 0) >= 1)
            threads = run.threads or 1
            slots = int(resources.get("GPU", 0)) if gpu else int(resources.get("CPU", 1) // threads)
            n = plan_workers(job, pending, run.jobs or max(1, slots))
            device = "gpu" if gpu else run.device
            pool = _Ray(job, WorkerSetup.here(threads, device), gpu)
        else:
            import jax

            default = usable_cores() if jax.default_backend() == "cpu" or run.device == "cpu" else 1
            n = plan_workers(job, pending, run.jobs or default)
            if n == 1:
                return _Serial(job, run.device), [0]
            threads = run.threads or max(1, usable_cores() // n)
            pool = _Processes(job, WorkerSetup.here(threads, run.device))
        logger.info("labelling on %d %s", n, pool.kind)
        return pool, pool.start(n)

    def __enter__(self) -> ChunkStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the workers (and a Ray instance started for this run)."""
        self._pool.close()
        if self._owns_ray:
            import ray

            ray.shutdown()
            self._owns_ray = False

    def __iter__(self) -> Iterator:
        pool, pieces, workers = self._pool, self.pieces, list(self._ids)
        current: dict[int, deque[tuple[int, int]]] = {w: deque() for w in workers}
        busy: dict[int, tuple[int, int]] = {}
        retries = self.run.retries

        def feed() -> None:  # give every idle worker its next chunk
            for w in workers:
                if w not in busy:
                    if not current[w]:
                        current[w] = self._next_piece(current)
                    if current[w]:
                        busy[w] = current[w].popleft()
                        pool.submit(w, *busy[w], self.scales.get(busy[w][0]))

        while True:
            feed()
            if not busy:
                return
            results, stop = [], None
            for w, reply in pool.wait():
                if isinstance(reply, _Lost):  # the worker is gone, with its chunk
                    lost, rest = busy.pop(w, None), current.pop(w)
                    workers.remove(w)
                    if lost is not None:
                        rest.appendleft(lost)
                    if rest:
                        pieces.insert(0, rest)
                    doing = f"chunk {lost[1]} of {self.job.sessions[lost[0]].path}" if lost is not None else "no chunk"
                    if retries == 0:
                        stop = WorkerError(f"a worker was lost while labelling {doing} ({reply.reason}); the chunks "
                                           "written so far are kept: resume the run")
                        break
                    retries -= 1
                    new = pool.replace(w)
                    logger.warning("a worker was lost while labelling %s (%s); replaced, %d more replacements "
                                   "allowed", doing, reply.reason, retries)
                    workers.append(new)
                    current[new] = deque()
                    continue
                busy.pop(w, None)
                for record in reply.records:
                    logging.getLogger(record.name).handle(record)
                if reply.error is None:
                    self.scales.setdefault(reply.session, reply.result.finger_scale)
                    results.append(reply.result)
                else:
                    try:
                        self._failed(reply, current)
                    except BaseException as e:  # noqa: BLE001 - raised below, once the results are written
                        stop = e
                        break
            if pool.asynchronous and stop is None:
                feed()  # the workers go on while the results are written
            yield from results
            if stop is not None:
                raise stop

    def _failed(self, reply: _Reply, current: Mapping[int, deque]) -> None:
        """Handle a chunk that raised: stop the run, or with ``continue_on_error`` its session (input errors)."""
        error = reply.error
        assert error is not None
        if not isinstance(error, (AutolabelError, OSError)):
            raise error from _RemoteTraceback(reply.traceback)
        if not self.run.continue_on_error:
            raise error
        session = self.job.sessions[reply.session]
        self.failures.setdefault(session.name, str(error))
        logger.error("%s (its other chunks are not labelled)", error)
        for piece in [*self.pieces, *current.values()]:
            for item in [x for x in piece if x[0] == reply.session]:
                piece.remove(item)
        self.pieces[:] = [p for p in self.pieces if p]

    def _next_piece(self, current: Mapping[int, deque]) -> deque:
        """Take an unstarted piece, else the back half of the largest piece being labelled if worth splitting."""
        if self.pieces:
            return self.pieces.pop(0)
        if not current:
            return deque()
        # A session whose finger scale is still being estimated is not shared: the scale is sent with each chunk.
        shared = [piece for piece in current.values() if piece and piece[0][0] in self.scales]
        if not shared:
            return deque()
        largest = max(shared, key=len)
        half = len(largest) // 2
        back = list(largest)[len(largest) - half:]
        if half and sum(self.job.chunk_frames(s, c) for s, c in back) >= _min_split_frames(self.job):
            for _ in range(half):
                largest.pop()
            return deque(back)
        return deque()


def label_chunks(job, pending: Sequence[tuple[int, int]], run, failures: dict[str, str]) -> ChunkStream:
    """Label the ``pending`` ``(session, chunk)`` pairs of ``job`` by ``run``'s workers (module docstring).

    Parameters
    ----------
    job : the :class:`~autolabel.label.LabelJob`.
    pending : the chunks to label.
    run : the :class:`~autolabel.label.RunSettings`.
    failures : where sessions that fail under ``run.continue_on_error`` are recorded.

    Returns
    -------
    ChunkStream
        the results as they arrive; close it (``with``) when done.
    """
    return ChunkStream(job, pending, run, failures)
