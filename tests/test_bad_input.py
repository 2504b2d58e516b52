"""Every user-facing script refuses bad input in one line before any work: exit status 2, a
message naming the key or file and what is allowed, no traceback (``HYBRIDRL_DEBUG=1`` shows
it).  The table runs the entry points in-process (``main(argv)``; ``BadInput`` is the exit);
a few cases run as real subprocesses to check what a user sees on stderr; and a training run
killed by SIGINT or SIGTERM closes its labeller pool (no leaked semaphores, no orphans)."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from omegaconf import OmegaConf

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


# ---------------------------------------------------------------------------------------------
# one grammar (hybridrl.cli.args.parse): every other user-facing script, the same refusals
# ---------------------------------------------------------------------------------------------
SCRIPTS = {  # script under scripts/: (a bad value, the key its message names)
    "experiments/robustness.py": (["arm=n4"], "arm"),
    "experiments/robust_students.py": (["episodes=0"], "episodes"),
    "experiments/n3_campaign.py": (["scale=huge"], "scale"),
    "experiments/teacher_eval.py": (["cases=[n3:wide]"], "cases"),
    "experiments/figures.py": (["figure=latency", "metric=gpu"], "metric"),
    "experiments/hold_test.py": (["per_bin=0"], "per_bin"),
    "experiments/latency.py": (["arms=[n4]"], "arms"),
    "experiments/depth_ladder.py": (["run_dir=/no/such/run"], "run_dir"),
    "experiments/distill_table.py": (["run_dir=/no/such/run"], "run_dir"),
    "experiments/history_student.py": (["variants=[h5:x:4]"], "variants"),
    "experiments/payload_stiffness.py": (["payload=0"], "payload"),
    "experiments/rq1_pressure_loop.py": (["outer=pid"], "outer"),
    "experiments/rq2_coupling.py": (["arms=[n1]"], "arms"),
    "experiments/rq3_tracking.py": (["quick=maybe"], "quick"),
    "experiments/rq4_hysteresis.py": (["benchmark=six_leg"], "benchmark"),
    "experiments/rq5_mpc_cost.py": (["solves=0"], "solves"),
    "bench_env.py": (["batches=[0]"], "batches"),
    "bench_fit.py": (["precisions=[fp16]"], "precisions"),
    "bench_labeller.py": (["backends=[local0]"], "backends"),
    "bench_mpc.py": (["soft=sometimes"], "soft"),
    "bench_policy.py": (["repeats=0"], "repeats"),
    "bench_rl.py": (["updates_per_step=0"], "updates_per_step"),
    "convergence_study.py": (["t_end=-1"], "t_end"),
    "model_report.py": (["configs=0"], "configs"),
    "report.py": (["only=[nope]"], "only"),
    "rollout_demo.py": (["fps=0"], "fps"),
    # its default student and out are relative to the repository: named here (the test runs
    # elsewhere)
    "export_robust.py": (["student={r}/models/n2_dagger_student_small.onnx", "out=x", "T_o=0"],
                         "T_o"),
    "backfill_provenance.py": (["overwrite=maybe"], "overwrite"),
    "examples/sb3_sac.py": (["task=wide"], "task"),
    "export.py": (["int8=maybe"], "int8"),
    "quantize.py": (["variants=[int4]"], "variants"),
    "evaluate.py": (["episodes=0"], "episodes"),
}


def _script(rel):
    return load_script(f"scripts/{rel}", "bad_input_" + rel.replace("/", "_").removesuffix(".py"))


def _prog(rel):
    return rel.rsplit("/", 1)[-1]


def _keys(mod):
    """The script's schema(s): {subcommand or None: dataclass}."""
    if hasattr(mod, "COMMANDS"):  # figures.py: figure=NAME selects the keys
        return {k: s for k, (s, _) in mod.COMMANDS.items()}
    for name in ("Keys", "RolloutDemoConfig", "ExportRobustConfig", "ExportKeys", "QuantizeKeys",
                 "EvaluateConfig"):
        if hasattr(mod, name):
            return {None: getattr(mod, name)}
    raise AssertionError(f"{mod.__name__}: no key schema")


@pytest.mark.parametrize("rel", sorted(SCRIPTS))
@pytest.mark.parametrize("case", ["unknown key", "bad value", "old flag"])
def test_every_script_refuses_bad_input_in_one_line(rel, case, capsys, tmp_path, monkeypatch):
    """An unknown key, a bad value and the old ``--flag`` grammar: ``BadInput`` (exit 2), one
    line naming the key (or the argument), before any work: nothing is created."""
    monkeypatch.chdir(tmp_path)
    mod = _script(rel)
    sub = ["figure=latency"] if rel.endswith("figures.py") else []
    argv, name = {"unknown key": (sub + ["colour=red"], "colour"),
                  "bad value": SCRIPTS[rel],
                  "old flag": (sub + ["--seed", "3"], "--seed")}[case]
    msg = _refused(mod.main, [a.format(r=ROOT) for a in argv], _prog(rel), name, capsys)
    if case == "unknown key":
        assert "unknown key" in msg and "allowed" in msg
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("rel", sorted(SCRIPTS))
def test_every_script_lists_its_keys_on_help(rel, capsys, monkeypatch, tmp_path):
    """``--help``: the docstring, then every key as ``name=default`` with what it allows; no
    work and nothing written."""
    monkeypatch.chdir(tmp_path)
    mod = _script(rel)
    for sub, schema in _keys(mod).items():
        mod.main(([f"figure={sub}"] if sub else []) + ["--help"])
        out = capsys.readouterr().out
        doc = sys.modules[mod.main.__module__].__doc__  # a shim runs hybridrl.cli's program
        assert out.startswith(doc.strip()[:40]) and "keys (key=default" in out
        defaults = dataclasses.asdict(schema())
        lines = {ln.split("=", 1)[0].strip(): ln for ln in out.splitlines()
                 if ln.startswith("  ") and "=" in ln}
        for k, v in defaults.items():
            assert k in lines, (rel, k, out[-2000:])
            # the default as shown reads back as that default: the help's text is the grammar's
            shown = lines[k].split("=", 1)[1].split("  ", 1)[0].strip()
            back = OmegaConf.to_container(OmegaConf.from_dotlist([f"{k}={shown}"]))[k]
            assert back == v or (v == "" and back is None), (rel, k, shown, v)
    assert not list(tmp_path.iterdir())


def test_figures_needs_the_figure_key(capsys):
    mod = _script("experiments/figures.py")
    msg = _refused(mod.main, ["out=x"], "figures.py", "figure", capsys)
    assert msg.endswith("figure: missing; allowed: latency, hold, distill, labels, rq6, rollout3d")
    _refused(mod.main, ["figure=distill"], "figures.py", "summary, stages", capsys)


@pytest.mark.parametrize("value, says", [
    ("{eps_abs:1e-6}", "needs a space after the colon"),  # YAML: the key 'eps_abs:1e-6'
    ("{eps_abss: 1e-6}", "unknown PIQP setting 'eps_abss'"),
    ("{eps_abs: abc}", "not a number"),
    ("[1, 2]", "expected a mapping"),
])
def test_bench_mpc_refuses_bad_solver_settings(value, says, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mod = _script("bench_mpc.py")
    msg = _refused(mod.main, [f"solver_settings={value}"], "bench_mpc.py", says, capsys)
    assert msg.split(": error: ")[1].startswith("solver_settings=")
    assert not list(tmp_path.iterdir())


def test_bench_mpc_merges_solver_settings_over_the_controllers():
    from hybridrl.teachers.mpc import DEFAULT_SOLVER_SETTINGS

    mod = _script("bench_mpc.py")
    assert mod.effective_settings({}) == DEFAULT_SOLVER_SETTINGS
    assert mod.effective_settings({"eps_abs": 1e-6}) == {**DEFAULT_SOLVER_SETTINGS,
                                                          "eps_abs": 1e-6}
    dropped = mod.effective_settings({"tau": None})
    assert "tau" not in dropped and len(dropped) == len(DEFAULT_SOLVER_SETTINGS) - 1
    # a reference over settings that dropped a key keeps it dropped
    ref = mod.effective_settings({"eps_abs": 1e-6}, base=dropped)
    assert "tau" not in ref and ref["eps_abs"] == 1e-6


COMMITTED = [  # (script, argv, the committed files it must not touch)
    ("experiments/latency.py", [], ["docs/latency.json"]),
    ("experiments/robustness.py", ["policy={r}/models/n2_dagger_student_small.onnx",
                                   "out={r}/docs/robustness_n2.json"], ["docs/robustness_n2.json"]),
    ("experiments/robustness.py", ["plot_only=[{r}/docs/robustness_n2.json]",
                                   "plot_stem={r}/docs/figures/robustness"],
     ["docs/figures/robustness.png"]),
    ("experiments/figures.py", ["figure=latency", "out={r}/docs/figures/latency"],
     ["docs/figures/latency.png", "docs/figures/latency.pdf"]),
    ("experiments/rq2_coupling.py", ["out={r}/docs/rq2_coupling.json"], ["docs/rq2_coupling.json"]),
    ("experiments/rq1_pressure_loop.py", ["out={r}/docs/results_tracking.md"],
     ["docs/results_tracking.md"]),
    ("experiments/teacher_eval.py", ["out={r}/docs/teacher_eval.json"], ["docs/teacher_eval.json"]),
    ("experiments/robust_students.py", ["policies=[{r}/models/n2_robust_student.onnx]",
                                        "out={r}/docs/robust_students_n2.json"],
     ["docs/robust_students_n2.json"]),
    ("experiments/payload_stiffness.py", ["out={r}/docs/payload_stiffness_n2.json"],
     ["docs/payload_stiffness_n2.json"]),
    ("bench_mpc.py", ["out={r}/docs/bench_mpc_avx2"], ["docs/bench_mpc_avx2/bench_mpc_n3.json"]),
    ("bench_policy.py", ["policy={r}/models/n2_dagger_student_small.onnx",
                         "out={r}/docs/bench_fast_n2.json"], ["docs/bench_fast_n2.json"]),
    ("rollout_demo.py", ["out={r}/docs/figures/rollout_n3.gif"], ["docs/figures/rollout_n3.gif"]),
]


@pytest.mark.parametrize("rel,argv,paths", COMMITTED)
def test_a_committed_file_is_replaced_only_when_told(rel, argv, paths, capsys, tmp_path,
                                                     monkeypatch):
    """A committed output (docs/, models/) is refused without ``overwrite=true``: one line
    naming the key and ``overwrite=true``, the file untouched."""
    monkeypatch.chdir(tmp_path)
    before = {p: (ROOT / p).stat().st_mtime_ns for p in paths}
    msg = _refused(_script(rel).main, [a.format(r=ROOT) for a in argv], _prog(rel),
                   "overwrite=true", capsys)
    assert "would replace the committed" in msg
    assert {p: (ROOT / p).stat().st_mtime_ns for p in paths} == before
    assert not list(tmp_path.iterdir())


def test_parse_lists_and_flags_as_yaml(tmp_path):
    """The grammar's values: lists, flags, null, quoted strings; a list default is a fresh copy
    per parse."""
    from hybridrl.cli.args import parse

    rob = _script("experiments/robustness.py")
    a = parse("robustness.py", rob.Keys, ["seeds=[1000,2000,3000]", "plot=true", "batch=null",
                                           "note='a: b, c'", "conditions=[]"])
    assert a["seeds"] == [1000, 2000, 3000] and a["plot"] is True and a["batch"] is None
    assert a["note"] == "a: b, c" and a["conditions"] == []
    b = parse("robustness.py", rob.Keys, [])
    assert b["seeds"] == [1000, 2000] and b["conditions"] is not rob.Keys().conditions
    b["seeds"].append(1)
    assert parse("robustness.py", rob.Keys, [])["seeds"] == [1000, 2000]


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
    ("quantize.py", ["policy={m}/n2_dagger_student_small.onnx", "variants=[fp32_folded]"],
     "overwrite=true"),
    ("quantize.py", ["policy={m}/n2_dagger_student_small.onnx", "episodes=0"], "episodes"),
    ("experiments/robustness.py", ["--policy", "x.onnx"], "--policy"),
    ("experiments/figures.py", ["figure=latency", "out={r}/docs/figures/latency"],
     "overwrite=true"),
    ("bench_env.py", ["env=maybe"], "env"),
])
def test_a_user_sees_one_line_and_status_2(script, args, name, files, tmp_path):
    """The real command line: stderr is the one line, stdout is empty, Hydra made no dir."""
    args = [a.format(d=files, m=ROOT / "models", r=ROOT) for a in args]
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
