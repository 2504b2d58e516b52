"""Every user-facing script refuses bad input in one line before any work: exit status 2, a
message naming the key or file and what is allowed, no traceback (``HYBRIDRL_DEBUG=1`` shows
it).  The table runs the entry points in-process (``main(argv)``; ``BadInput`` is the exit);
a few cases run as real subprocesses to check what a user sees on stderr; and a training run
killed by SIGINT or SIGTERM closes its labeller pool (no leaked semaphores, no orphans)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hybridrl.config import BadInput, ConfigError
from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def train():
    return load_script("scripts/train.py", "train_script")


@pytest.fixture(scope="module")
def evaluate():
    return load_script("scripts/evaluate.py", "evaluate_script")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_input")
    (d / "corrupt.onnx").write_bytes(b"this is not an ONNX protobuf")
    (d / "corrupt.pt2").write_bytes(b"nor a torch.export archive")
    return d


TRAIN_CASES = [  # (argv, the key or file the message names)
    (["resume=true"], "run_dir"),
    (["fit.lr=abc"], "fit.lr"),
    (["fit.lr=-1"], "fit.lr"),
    (["labeller.workers=-2"], "labeller.workers"),
    (["seed=abc"], "seed"),
    (["seed=1.5"], "seed"),
    (["algo=nope"], "algo=nope"),
    (["foo=1"], "foo"),
    (["+fit.foo=1"], "fit.foo"),
    (["fit.lr=["], "fit.lr=["),
    (["student.widths=[256,0]"], "student.widths"),
    (["fit.select=loss"], "fit.select"),
    (["progress=maybe"], "progress"),
    (["env.train_plants=[mass0]"], "env.train_plants"),
    (["budget.eval_seeds=[]"], "budget.eval_seeds"),
    (["algo.dataset_in=/no/such/dataset"], "algo.dataset_in"),
    (["algo.beta=2"], "algo.beta"),
    (["arm=n3", "teacher.supported_n=[1,2]"], "arm.n"),
    (["fit.tube_radius=0.5"], "fit.tube_radius"),
    (["fit.epochs=${nope}"], "fit.epochs"),
]

EVALUATE_CASES = [
    (["policy={d}/missing.onnx"], "policy='{d}/missing.onnx'"),
    (["policy={d}/corrupt.onnx"], "policy='{d}/corrupt.onnx'"),
    (["policy={d}/corrupt.pt2"], "policy='{d}/corrupt.pt2'"),
    (["episodes=abc"], "episodes"),
    (["episodes=0"], "episodes"),
    (["payload=-1"], "payload"),
    (["mass_scale=0"], "mass_scale"),
    (["seed=abc"], "seed"),
    (["polcy=teacher"], "polcy"),
    (["task=wide"], "task"),
    (["teacher_name=pid"], "teacher_name"),
    (["out={d}/no/such/dir/result.json"], "out"),
    (["action_gap=true"], "action_gap"),
    (["teacher"], "'teacher'"),
    (["episodes=[1,"], "episodes=[1,"),
]


def _refused(main, argv, prog, name, capsys):
    with pytest.raises(BadInput) as e:
        main(argv)
    err = e.value
    assert err.code == 2
    msg = str(err)
    assert msg.startswith(f"{prog}: error: ") and "\n" not in msg
    assert name in msg, msg
    out = capsys.readouterr()
    assert "Traceback" not in out.err + out.out
    return msg


@pytest.mark.parametrize("argv,name", TRAIN_CASES)
def test_train_refuses_bad_input(train, argv, name, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _refused(train.main, argv, "train.py", name, capsys)
    assert not list(tmp_path.iterdir())  # refused before any work: nothing created


@pytest.mark.parametrize("argv,name", EVALUATE_CASES)
def test_evaluate_refuses_bad_input(evaluate, files, argv, name, capsys):
    argv = [a.format(d=files) for a in argv]
    _refused(evaluate.main, argv, "evaluate.py", name.format(d=files), capsys)


def test_the_messages_say_what_is_allowed(train, evaluate, files, capsys):
    assert _refused(train.main, ["fit.lr=-1"], "train.py", "fit.lr", capsys) == \
        "train.py: error: fit.lr=-1: expected a number > 0"
    assert _refused(train.main, ["resume=true"], "train.py", "run_dir", capsys) == \
        "train.py: error: resume=true needs run_dir=<the run to continue>"
    assert _refused(evaluate.main, ["mass_scale=0"], "evaluate.py", "mass_scale", capsys) == \
        "evaluate.py: error: mass_scale=0: expected a number > 0"
    msg = _refused(evaluate.main, [f"policy={files}/missing.onnx"], "evaluate.py", "policy",
                   capsys)
    assert msg.endswith("missing.onnx': no such file")


def test_debug_flag_shows_the_original_exception(train, evaluate, monkeypatch):
    monkeypatch.setenv("HYBRIDRL_DEBUG", "1")
    with pytest.raises(ConfigError, match="fit.lr"):
        train.main(["fit.lr=abc"])
    with pytest.raises(ConfigError, match="payload"):
        evaluate.main(["payload=-1"])


def _run(args, tmp, env=None):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=tmp,
                          timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


@pytest.mark.parametrize("script,args,name", [
    ("train.py", ["resume=true"], "run_dir"),
    ("train.py", ["fit.lr=abc"], "fit.lr"),
    ("evaluate.py", ["policy={d}/corrupt.onnx"], "corrupt.onnx"),
    ("export.py", ["bogus=1", "checkpoint=c.pt", "out=o"], "bogus"),
    # a committed model is not overwritten unless told (its files are compared below)
    ("export.py", ["policy={m}/n2_dagger_student_small.onnx", "out={m}/n2_dagger_student_small"],
     "overwrite=true"),
    ("quantize.py", ["policy={m}/n2_dagger_student_small.onnx", "variants=fp32_folded"],
     "overwrite=true"),
    ("quantize.py", ["policy={m}/n2_dagger_student_small.onnx", "episodes=0"], "episodes"),
])
def test_a_user_sees_one_line_and_status_2(script, args, name, files, tmp_path):
    """The real command line: stderr is the one line, stdout is empty, Hydra made no dir."""
    args = [a.format(d=files, m=ROOT / "models") for a in args]
    models = {f: f.stat().st_mtime_ns for f in (ROOT / "models").iterdir()}
    r = _run([str(ROOT / "scripts" / script), *args, f"hydra.run.dir={tmp_path}/hydra"]
             if script == "train.py" else [str(ROOT / "scripts" / script), *args], tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1 and name in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and r.stdout == ""
    assert not (tmp_path / "hydra").exists()
    assert {f: f.stat().st_mtime_ns for f in (ROOT / "models").iterdir()} == models


def test_debug_flag_on_the_command_line(tmp_path):
    r = _run([str(ROOT / "scripts" / "evaluate.py"), "seed=abc"], tmp_path,
             {"HYBRIDRL_DEBUG": "1"})
    assert r.returncode != 0 and "Traceback" in r.stderr and "seed='abc'" in r.stderr


# ---------------------------------------------------------------------------------------------
# a killed run closes its labeller pool
# ---------------------------------------------------------------------------------------------
def _children(pid):
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("sig,group,status", [(signal.SIGINT, True, 130),
                                              (signal.SIGTERM, False, 143)])
def test_a_killed_run_closes_the_labeller_pool(tmp_path, sig, group, status):
    """Ctrl-C in a terminal (SIGINT to the whole process group) or SIGTERM to the main process
    while the local labeller pool works: one line, the pool shut down, no leaked-semaphore
    warning, no worker left behind.  The kill lands while the worker is still starting or
    labelling the chunks it was handed: the pool abandons that work (its workers terminated),
    where it used to wait for it, 25-55 s on this machine and past the 90 s below in the whole
    suite from a fresh clone (cold imports, the other test worker on the CPUs)."""
    # a demonstration budget far beyond what runs before the kill: the run must not finish first
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "algo=bc", "teacher=lqr",
           "labeller.backend=local", "labeller.workers=1", "progress=false",
           f"run_dir={tmp_path}/run", "budget.demo_episodes=40000", "budget.rollout_batch=400",
           "env.max_steps=200", "student.widths=[16]", "eval.final=false", "eval.export=false"]
    def as_from_a_terminal():
        # the run starts as a shell in a terminal starts it: SIGINT at its default.  A test run
        # that was itself started in the background by a non-interactive shell (``make test &``)
        # inherits SIGINT ignored (POSIX), and a process that starts with SIGINT ignored
        # rightly keeps ignoring it, which is not the case under test
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"},
                         start_new_session=True, preexec_fn=as_from_a_terminal)
    try:
        t0 = time.monotonic()
        while len(_children(p.pid)) < 2 and time.monotonic() - t0 < 90:  # tracker + worker
            time.sleep(0.2)
        kids = _children(p.pid)
        assert len(kids) >= 2 and p.poll() is None, "the pool did not start"
        time.sleep(1.0)  # the worker is importing or labelling
        if group:
            os.killpg(p.pid, sig)
        else:
            os.kill(p.pid, sig)
        _, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == status, err[-3000:]
    assert "leaked semaphore" not in err and "Traceback" not in err, err[-3000:]
    assert err.strip().splitlines() == [
        f"train.py: interrupted by {sig.name} (labeller pool closed); continue with "
        f"run_dir={tmp_path}/run resume=true"]
    time.sleep(0.5)
    assert not [k for k in kids if Path(f"/proc/{k}").exists()
                and "zombie" not in Path(f"/proc/{k}/status").read_text()]
