"""The labeller pool: label batches of (state, goal) with the teacher's action, in parallel.

A *teacher factory* is a picklable zero-argument callable returning an object with

    label(x: np.ndarray [M, 6N], q_goal: np.ndarray [M, 2N], d_hat=None)
        -> (action [M, 2N], ok [M] bool)

(the student's normalized action and a flag per failed solve; ``d_hat`` [M, 2N], when given, is
the estimator teacher's disturbance estimate at each state and travels with its rows).  Each worker builds its teacher
once (so its QPs are built once and reused); the pool groups requests by goal so that a worker
sees runs of the same reference.  Labels come back in input order.  Backends:

* ``"serial"``: in this process (the reference for the others);
* ``"local"``: a ``concurrent.futures.ProcessPoolExecutor`` sized to the machine;
* ``"ray"``: Ray actors, started locally with ``ray.init()`` by default or on an existing
  cluster with ``ray_address=...``, so that labelling scales past one machine.

Throughput: one task is a chunk of up to ``chunk_size`` rows of one goal (one worker call, one
QP reused for all of them); local workers are pinned one to a CPU (``pin``), and
``Labeller.start`` starts every worker, and can set up given goals in each, before the first
batch (otherwise a worker is spawned, imports and linearizes inside the first calls).
``LabelResult.labels_per_cpu_s`` is the rate per core of the workers' own CPU time.

A worker that dies mid-batch is replaced and only its unfinished chunks are relabelled:
nothing is lost and nothing is labelled twice (completed chunks are kept by chunk id).

Interruption: local workers start with SIGINT ignored, so a Ctrl-C in a terminal (sent to the
whole process group) reaches only the main process; its ``KeyboardInterrupt`` unwinds to
``close()`` (a ``with`` block or a ``finally``), which shuts the pool down and releases its
semaphores.  Work that was still in flight (the interrupted ``label`` or ``start`` call's
chunks) is abandoned: ``close()`` terminates those workers instead of waiting for them, since
waiting means a worker still importing and building its teacher (tens of seconds from a fresh
clone, more on a loaded machine) and then labelling every chunk already handed to it, and
nobody reads those labels.  A script that wants the same on SIGTERM turns it into
``KeyboardInterrupt`` (``scripts/train.py`` does).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

_TEACHER = None  # the per-process teacher of a local worker
_BARRIER = None  # the pool's barrier for Labeller.start (one warm-up task per worker)


@contextmanager
def _sigint_ignored():
    """SIGINT ignored for the block (main thread only; elsewhere a no-op), so that a process
    started inside inherits SIG_IGN through exec; and blocked, so that a Ctrl-C arriving
    meanwhile is not lost but stays pending (a blocked signal is never discarded as ignored on
    Linux) and reaches this process when the block ends.  Starting a spawn worker can take
    seconds (the parent writes the worker's preparation data into a pipe the child reads only
    after its interpreter has started): a SIGINT in that window used to be dropped, and the run
    went on (measured from a fresh clone by tests/test_bad_input.py)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) \
        if hasattr(signal, "pthread_sigmask") else None
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a pending SIGINT arrives here


class _Pool(ProcessPoolExecutor):
    """The local backend's executor: workers start with SIGINT ignored, and ``abandon``.

    ``_spawn_process`` (CPython 3.11's hook, which starts one worker and records it in
    ``_processes``) runs inside ``_sigint_ignored``: the worker inherits SIGINT ignored (through
    fork, or exec for spawn; Python then installs no KeyboardInterrupt handler), so it is not
    interrupted while importing, and a Ctrl-C meanwhile is raised in this process only once
    the worker is recorded, so that ``abandon`` and ``shutdown`` know every worker there is.
    """

    def _spawn_process(self):
        with _sigint_ignored():
            super()._spawn_process()

    def abandon(self) -> None:
        """Shut down without the work in flight: every worker is terminated (SIGTERM; SIGKILL
        after 5 s), pending calls are cancelled, and the executor's manager thread, which
        sees the workers gone, fails the running futures and releases the queues."""
        procs = list((self._processes or {}).values())
        for p in procs:
            if p.exitcode is None:
                p.terminate()
        self.shutdown(wait=True, cancel_futures=True)
        for p in procs:  # joined already where the manager thread ran; here if it never started
            p.join(5)
            if p.exitcode is None:
                p.kill()
                p.join()


def _init_worker(factory, slot=None, cpus=None, barrier=None):
    """A local worker: one torch thread, pinned to one CPU when ``cpus`` is given (the
    ``slot``-th worker of its pool, a shared counter, takes ``cpus[slot % len(cpus)]``), its
    teacher built once."""
    global _TEACHER, _BARRIER
    import torch

    torch.set_num_threads(1)
    if cpus and slot is not None and hasattr(os, "sched_setaffinity"):
        with slot.get_lock():
            k = slot.value
            slot.value += 1
        try:
            os.sched_setaffinity(0, {cpus[k % len(cpus)]})
        except OSError:  # a CPU set the worker may not use (cgroup limits): leave it unpinned
            pass
    _BARRIER = barrier
    _TEACHER = factory()


def _start_worker(x, qg, d):
    """``Labeller.start``'s task: wait until every worker holds one such task (so each runs
    exactly one), then label the warm-up rows (their goals' QPs set up in this worker)."""
    if _BARRIER is not None:
        _BARRIER.wait(timeout=600)
    if x is not None and len(x):
        _call(_TEACHER, x, qg, d)
    return os.getpid()


def _maybe_die(cid, kill):
    """Test hook: ``kill = (chunk_id, marker_path)`` makes the worker handling that chunk die
    once (the marker file records that it already happened)."""
    if kill is not None and cid == kill[0] and not os.path.exists(kill[1]):
        with open(kill[1], "w") as f:
            f.write(str(os.getpid()))
        os._exit(17)


def _call(teacher, x, qg, d, jac=False):
    """-> (action, ok, jacobian or None)."""
    if jac:
        a, J, ok = teacher.label_with_jacobian(x, qg, d)
        return a, ok, np.asarray(J, dtype=np.float32)
    a, ok = teacher.label(x, qg) if d is None else teacher.label(x, qg, d)
    return a, ok, None


def _rows(d, ids):
    return None if d is None else d[ids]


def _label_chunk(cid, x, qg, kill=None, d=None, jac=False):
    _maybe_die(cid, kill)
    c0 = time.thread_time()
    a, ok, J = _call(_TEACHER, x, qg, d, jac)
    return cid, np.asarray(a), np.asarray(ok, dtype=bool), J, time.thread_time() - c0


@dataclass
class LabelResult:
    """Labels in input order."""

    action: np.ndarray  # [M, 2N]
    ok: np.ndarray  # [M] bool, False where the teacher's solve failed
    seconds: float
    restarts: int  # workers replaced during this call
    jac: np.ndarray | None = None  # [M, 2N, 4N] d action / d x_slow (``jacobian=True``)
    cpu_seconds: float = float("nan")  # the workers' thread CPU time in their teachers' calls

    @property
    def n_failed(self) -> int:
        return int((~self.ok).sum())

    @property
    def labels_per_s(self) -> float:
        return len(self.ok) / max(self.seconds, 1e-12)

    @property
    def labels_per_cpu_s(self) -> float:
        """Labels per second of a worker's own CPU time: what one core gives when the worker
        has it to itself (insensitive to other processes' load; not to their cache traffic)."""
        return len(self.ok) / max(self.cpu_seconds, 1e-12)


class Labeller:
    """Parallel teacher labelling.  See the module docstring.

    factory: picklable zero-argument callable returning a teacher with ``label``.
    backend: "serial" | "local" | "ray"; workers: number of worker processes/actors (default:
    the machine's CPU count); chunk_size: states per task.  pin: local workers pinned one to a
    CPU (``os.sched_setaffinity``, worker k on the k-th CPU this process may use, cycling), so
    that workers do not migrate and share caches; off where the platform has no affinity
    call.  ``start`` starts every worker before the first batch (and can set up goals in all).
    """

    BACKENDS = ("serial", "local", "ray")

    def __init__(self, factory, backend: str = "local", workers: int | None = None,
                 chunk_size: int = 256, ray_address: str | None = None,
                 ray_init_kwargs: dict | None = None, max_restarts: int = 8, pin: bool = True):
        if backend not in self.BACKENDS:
            raise ValueError(f"backend={backend!r} is not one of {self.BACKENDS}")
        if chunk_size < 1:
            raise ValueError(f"chunk_size={chunk_size!r} must be >= 1")
        self.factory = factory
        self.backend = backend
        self.workers = int(workers or os.cpu_count() or 1)
        if self.workers < 1:
            raise ValueError(f"workers={workers!r} must be >= 1")
        self.chunk_size = int(chunk_size)
        self.ray_address = ray_address
        self.ray_init_kwargs = dict(ray_init_kwargs or {})
        self.max_restarts = int(max_restarts)
        self.pin = bool(pin) and hasattr(os, "sched_setaffinity")
        self._pool = None
        self._busy = False  # a local call's chunks are in flight (set until it returns: close)
        self._barrier = None
        self._actors = None
        self._serial = None
        self._kill = None  # test hook, see _maybe_die
        self._jac = False  # this call's jacobian flag

    # ------------------------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        """Shut the pool down (and Ray's actors).  Idle local workers are stopped in order; if
        a call was interrupted with chunks still in flight, its workers are terminated instead
        (module docstring, "Interruption")."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            busy, self._busy = self._busy, False
            if busy:
                pool.abandon()
            else:
                pool.shutdown(wait=True, cancel_futures=True)
        if self._actors is not None:
            import ray

            for a in self._actors:
                ray.kill(a)
            self._actors = None

    # ------------------------------------------------------------------------------------------
    def _chunks(self, x, qg, chunk_size=None):
        """Group by goal (stable), then cut into chunks.  Returns a list of index arrays."""
        _, inv = np.unique(qg, axis=0, return_inverse=True)
        order = np.argsort(inv.reshape(-1), kind="stable")
        c = int(chunk_size or self.chunk_size)
        return [order[i:i + c] for i in range(0, len(order), c)]

    def label(self, x, q_goal, d_hat=None, chunk_size: int | None = None,
              jacobian: bool = False) -> LabelResult:
        """Label states x [M, 6N] toward joint-space goals q_goal [M, 2N] (numpy or torch);
        d_hat [M, 2N]: the estimator teacher's estimate at each state (None: no estimator).
        chunk_size: states per task for this call (default ``self.chunk_size``; a small batch
        labelled every env step splits as ceil(M / workers) to keep every worker busy).
        jacobian: also return each label's Jacobian with respect to the slow state
        (``LabelResult.jac``; the teacher's ``label_with_jacobian``)."""
        def arr(v):
            return np.asarray(v.detach().cpu() if hasattr(v, "detach") else v, dtype=np.float64)

        x, qg = arr(x), arr(q_goal)
        if x.ndim != 2 or qg.ndim != 2 or len(x) != len(qg):
            raise ValueError(f"x {x.shape} and q_goal {qg.shape} must be [M, 6N] and [M, 2N]")
        d = None if d_hat is None else arr(d_hat)
        if d is not None and d.shape != qg.shape:
            raise ValueError(f"d_hat {d.shape} must have the shape of q_goal {qg.shape}")
        t0 = time.perf_counter()
        M = len(x)
        if M == 0:
            return LabelResult(np.zeros((0, qg.shape[1])), np.zeros(0, bool), 0.0, 0,
                               cpu_seconds=0.0)
        if chunk_size is not None and int(chunk_size) < 1:
            raise ValueError(f"chunk_size={chunk_size!r} must be >= 1")
        chunks = self._chunks(x, qg, chunk_size)
        run = {"serial": self._run_serial, "local": self._run_local, "ray": self._run_ray}
        self._jac = bool(jacobian)
        done, restarts = run[self.backend](x, qg, d, chunks)
        a0, _, j0, _ = next(iter(done.values()))
        action = np.zeros((M, a0.shape[1]), dtype=a0.dtype)
        ok = np.zeros(M, dtype=bool)
        jac = np.zeros((M, *j0.shape[1:]), dtype=np.float32) if jacobian else None
        cpu = 0.0
        for cid, ids in enumerate(chunks):
            a, o, J, c = done[cid]
            action[ids] = a
            ok[ids] = o
            cpu += c
            if jacobian:
                jac[ids] = J
        return LabelResult(action, ok, time.perf_counter() - t0, restarts, jac, cpu)

    # ------------------------------------------------------------------------------------------
    def _run_serial(self, x, qg, d, chunks):
        if self._serial is None:
            self._serial = self.factory()
        done = {}
        for cid, ids in enumerate(chunks):
            c0 = time.thread_time()
            a, o, J = _call(self._serial, x[ids], qg[ids], _rows(d, ids), self._jac)
            done[cid] = (np.asarray(a), np.asarray(o, dtype=bool), J, time.thread_time() - c0)
        return done, 0

    def _new_pool(self):
        ctx = multiprocessing.get_context()  # what ProcessPoolExecutor takes by default
        cpus = sorted(os.sched_getaffinity(0)) if self.pin else None
        slot = ctx.Value("i", 0) if self.pin else None
        self._barrier = ctx.Barrier(self.workers)
        return _Pool(max_workers=self.workers, mp_context=ctx, initializer=_init_worker,
                     initargs=(self.factory, slot, cpus, self._barrier))

    def start(self, x=None, q_goal=None, d_hat=None) -> float:
        """Start every worker and build its teacher now (not inside the first ``label`` call);
        with x [M, 6N] and q_goal [M, 2N], every worker also labels those rows, so that their
        goals' QPs (linearization and solver setup, per worker) are set up in all of them (one
        row per goal is enough).  -> seconds taken."""
        t0 = time.perf_counter()
        arr = (lambda v: None if v is None else
               np.asarray(v.detach().cpu() if hasattr(v, "detach") else v, dtype=np.float64))
        x, qg, d = arr(x), arr(q_goal), arr(d_hat)
        if (x is None) != (qg is None):
            raise ValueError("start needs both x and q_goal, or neither")
        if self.backend == "serial":
            if self._serial is None:
                self._serial = self.factory()
            if x is not None and len(x):
                _call(self._serial, x, qg, d)
        elif self.backend == "local":
            if self._pool is None:
                self._pool = self._new_pool()
            self._busy = True
            futs = [self._pool.submit(_start_worker, x, qg, d) for _ in range(self.workers)]
            for f in futs:
                f.result()
            self._busy = False
        else:  # ray: every actor created and given the warm-up rows
            import ray

            refs = [a.label.remote(-1, x, qg, None, d) for a in self._ray_actors()
                    if x is not None and len(x)]
            ray.get(refs)
        return time.perf_counter() - t0

    def _run_local(self, x, qg, d, chunks):
        done, restarts = {}, 0
        pending_ids = list(range(len(chunks)))
        while pending_ids:
            if self._pool is None:
                self._pool = self._new_pool()
            self._busy = True
            futs = {self._pool.submit(_label_chunk, cid, x[chunks[cid]], qg[chunks[cid]],
                                      self._kill, _rows(d, chunks[cid]), self._jac): cid
                    for cid in pending_ids}
            broken = False
            remaining = set(futs)
            while remaining:
                finished, remaining = wait(remaining, return_when=FIRST_COMPLETED)
                for f in finished:
                    try:
                        cid, a, o, J, c = f.result()
                        done[cid] = (a, o, J, c)
                    except BrokenProcessPool:
                        broken = True
            if broken:
                # a worker died: the executor is unusable, replace it and relabel what is missing
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
                restarts += 1
                if restarts > self.max_restarts:
                    raise RuntimeError(f"labelling workers died {restarts} times in one call "
                                       f"(max_restarts={self.max_restarts})")
            pending_ids = [cid for cid in range(len(chunks)) if cid not in done]
        self._busy = False
        return done, restarts

    def _ray_actors(self):
        """The Ray actors (Ray started and the actors created on first use)."""
        import ray

        if not ray.is_initialized():
            kw = dict(include_dashboard=False, log_to_driver=False)
            if not self.ray_address:
                kw["num_cpus"] = self.workers
            kw.update(self.ray_init_kwargs)
            ray.init(address=self.ray_address, **kw)
        if self._actors is None:
            Actor = ray.remote(num_cpus=1)(_RayTeacher)
            self._actors = [Actor.remote(self.factory) for _ in range(self.workers)]
        return self._actors

    def _run_ray(self, x, qg, d, chunks):
        import ray

        Actor = ray.remote(num_cpus=1)(_RayTeacher)
        self._ray_actors()
        done, restarts = {}, 0
        queue = list(range(len(chunks)))
        inflight = {}
        free = list(range(len(self._actors)))
        while queue or inflight:
            while queue and free:
                w = free.pop()
                cid = queue.pop(0)
                ref = self._actors[w].label.remote(cid, x[chunks[cid]], qg[chunks[cid]], self._kill,
                                                   _rows(d, chunks[cid]), self._jac)
                inflight[ref] = (w, cid)
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                w, cid = inflight.pop(ref)
                try:
                    _, a, o, J, c = ray.get(ref)
                    done[cid] = (a, o, J, c)
                except ray.exceptions.RayActorError as err:
                    restarts += 1
                    if restarts > self.max_restarts:
                        raise RuntimeError(
                            f"Ray labelling workers died {restarts} times in one call "
                            f"(max_restarts={self.max_restarts}); last error: {err}") from err
                    self._actors[w] = Actor.remote(self.factory)  # replace the dead worker
                    queue.insert(0, cid)
                free.append(w)
        return done, restarts


class _RayTeacher:
    """A Ray actor holding one teacher (its QPs built once)."""

    def __init__(self, factory):
        import torch

        torch.set_num_threads(1)
        self.teacher = factory()

    def label(self, cid, x, qg, kill=None, d=None, jac=False):
        _maybe_die(cid, kill)
        c0 = time.thread_time()
        a, ok, J = _call(self.teacher, x, qg, d, jac)
        return cid, np.asarray(a), np.asarray(ok, dtype=bool), J, time.thread_time() - c0
