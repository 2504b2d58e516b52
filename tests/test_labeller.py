"""The labeller pool: same labels on every backend, input order kept, worker death survived."""

import signal
import threading

import numpy as np
import pytest

from hybridrl.teachers.labeller import Labeller


class GravityPDTeacher:
    """A deterministic teacher for the pool's mechanics: a PD toward q_goal with gravity
    feedforward, on the real plant model (its cost is not the point here)."""

    def __init__(self, n=2):
        import torch

        from hybridrl.plant import presets

        self.torch = torch
        self.p = presets(n)

    def label(self, x, q_goal):
        torch = self.torch
        from hybridrl.actions import commands_to_action
        from hybridrl.plant.dynamics import split_state
        from hybridrl.plant.linearize import holding_inputs

        xt, qg = torch.as_tensor(x), torch.as_tensor(q_goal)
        q, qd, P, z = split_state(self.p, xt)
        tau0, P0 = holding_inputs(self.p, qg)
        tau = tau0 + 10 * (qg[:, 0::2] - q[:, 0::2]) - qd[:, 0::2]
        Pc = P0 + 1e6 * (qg[:, 1::2] - q[:, 1::2])
        a = commands_to_action(self.p, tau, Pc)
        ok = (a.abs() < 1).all(-1)  # "failed" where a command saturates: some rows fail
        return a.numpy(), ok.numpy()


def _data(M=300, seed=0):
    rng = np.random.default_rng(seed)
    x = np.zeros((M, 12))
    x[:, 0::6] = rng.uniform(-1, 1, (M, 2))
    x[:, 1::6] = rng.normal(0, 0.5, (M, 2))
    x[:, 2::6] = rng.uniform(0.055, 0.075, (M, 2))
    goals = np.stack([np.array([0.3, 0.065, -0.4, 0.07]), np.array([-0.2, 0.06, 0.5, 0.062]),
                      np.array([1.0, 0.07, 0.2, 0.075])])
    qg = goals[rng.integers(0, 3, M)]
    return x, qg


def test_serial_and_local_pool_agree_in_input_order():
    x, qg = _data()
    # the same chunking on every backend: this teacher evaluates a chunk as one batch, and
    # batched float arithmetic may differ in the last bit between batch compositions
    with Labeller(GravityPDTeacher, backend="serial", chunk_size=37) as s:
        ref = s.label(x, qg)
    direct_a, direct_ok = GravityPDTeacher().label(x, qg)
    np.testing.assert_allclose(ref.action, direct_a, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ref.ok, direct_ok)
    assert 0 < ref.n_failed < len(x)
    with Labeller(GravityPDTeacher, backend="local", workers=2, chunk_size=37) as loc:
        out = loc.label(x, qg)
    np.testing.assert_array_equal(out.action, ref.action)
    np.testing.assert_array_equal(out.ok, ref.ok)


def test_local_pool_survives_a_killed_worker(tmp_path):
    x, qg = _data(200, 1)
    ref = Labeller(GravityPDTeacher, backend="serial", chunk_size=20).label(x, qg)
    lab = Labeller(GravityPDTeacher, backend="local", workers=2, chunk_size=20)
    lab._kill = (3, str(tmp_path / "died"))
    try:
        out = lab.label(x, qg)
    finally:
        lab.close()
    assert (tmp_path / "died").exists()  # the worker really died
    assert out.restarts >= 1
    np.testing.assert_array_equal(out.action, ref.action)
    np.testing.assert_array_equal(out.ok, ref.ok)


def test_ray_backend_agrees_and_survives_a_killed_actor(tmp_path):
    ray = pytest.importorskip("ray")
    x, qg = _data(120, 2)
    ref = Labeller(GravityPDTeacher, backend="serial", chunk_size=30).label(x, qg)
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    lab = Labeller(GravityPDTeacher, backend="ray", workers=2, chunk_size=30,
                   ray_init_kwargs={"runtime_env": {"env_vars": {"PYTHONPATH": here}}})
    try:
        out = lab.label(x, qg)
        np.testing.assert_array_equal(out.action, ref.action)
        lab._kill = (1, str(tmp_path / "died"))
        out2 = lab.label(x, qg)
        assert (tmp_path / "died").exists() and out2.restarts >= 1
        np.testing.assert_array_equal(out2.action, ref.action)
        np.testing.assert_array_equal(out2.ok, ref.ok)
    finally:
        lab.close()
        ray.shutdown()


def test_bad_input():
    with pytest.raises(ValueError, match="backend='gpu'"):
        Labeller(GravityPDTeacher, backend="gpu")
    with pytest.raises(ValueError, match="must be"):
        Labeller(GravityPDTeacher, backend="serial").label(np.zeros((3, 12)), np.zeros((2, 4)))


def test_start_starts_and_pins_every_worker():
    import os

    x, qg = _data(120, 3)
    ref = Labeller(GravityPDTeacher, backend="serial", chunk_size=30).label(x, qg)
    cpus = sorted(os.sched_getaffinity(0))
    with Labeller(GravityPDTeacher, backend="local", workers=2, chunk_size=30) as lab:
        assert lab.start(x[:3], qg[:3]) > 0
        procs = list(lab._pool._processes.values())
        assert len(procs) == 2  # both started before the first batch
        if lab.pin:
            pinned = [os.sched_getaffinity(pr.pid) for pr in procs]
            assert all(len(a) == 1 for a in pinned)
            assert sorted(next(iter(a)) for a in pinned) == [cpus[k % len(cpus)] for k in range(2)]
        out = lab.label(x, qg)
    np.testing.assert_array_equal(out.action, ref.action)
    assert out.cpu_seconds > 0 and out.labels_per_cpu_s > 0
    with Labeller(GravityPDTeacher, backend="local", workers=2, chunk_size=30, pin=False) as lab:
        lab.start()
        procs = list(lab._pool._processes.values())
        assert all(os.sched_getaffinity(pr.pid) == set(cpus) for pr in procs)


class SlowTeacher(GravityPDTeacher):
    """A teacher whose every call takes a minute: work that an interrupt must not wait for."""

    def label(self, x, q_goal):
        import time

        time.sleep(60)
        return super().label(x, q_goal)


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signal handlers are set in the main thread only")
def test_close_abandons_the_chunks_of_an_interrupted_call():
    """A KeyboardInterrupt (Ctrl-C, or SIGTERM turned into one) while the workers label: close()
    terminates them at once instead of waiting for chunks whose labels nobody reads; after a
    call that returned, close() stops the idle workers in order (exit status 0)."""
    import time

    x, qg = _data(40, 4)

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, interrupt)
    lab = Labeller(SlowTeacher, backend="local", workers=2, chunk_size=10, pin=False)
    try:
        lab.start()  # both workers up: the interrupt lands while they label
        procs = list(lab._pool._processes.values())
        signal.setitimer(signal.ITIMER_REAL, 0.5)
        with pytest.raises(KeyboardInterrupt):
            lab.label(x, qg)  # 4 chunks of a minute each on 2 workers
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        t0 = time.monotonic()
        lab.close()
        took = time.monotonic() - t0
    assert took < 20, f"close() waited {took:.0f} s for the abandoned chunks"
    assert [p.exitcode for p in procs] == [-signal.SIGTERM] * 2
    with Labeller(GravityPDTeacher, backend="local", workers=2, chunk_size=10, pin=False) as lab:
        lab.label(x, qg)
        procs = list(lab._pool._processes.values())
    assert [p.exitcode for p in procs] == [0, 0]
