"""The N = 3 distillation campaign of the paper (Table "Three-segment arm") as one command.

    python scripts/experiments/n3_campaign.py --out runs/n3 --scale paper      # the full campaign
    python scripts/experiments/n3_campaign.py --out runs/n3 --scale small      # this machine's scale
    python scripts/experiments/n3_campaign.py --out runs/n3 --dry-run          # print the steps

Steps (each a ``scripts/train.py`` or experiment-script call; a step whose output already exists
is skipped, so an interrupted campaign continues where it stopped, and every train.py run is
itself resumable):

1. narrow task: BC + two DAgger rounds with [256, 256]; then round 3 with [1024, 1024] and the
   hold-phase weight w_h = 6 on that aggregate (paper: 17.7 -> 64.1 -> 78.8 -> 86.8 %);
2. widened task: [1024] x 3 with (sin, cos) (``arm=n3``), uniform DAgger rounds until the
   held-out success stops improving, checkpoints selected by settled success on 100 held-out
   rollouts (``fit.select=success``);
3. the failure diagnostic of that student (``scripts/evaluate.py diagnose=true``) and two
   hard-region rounds on its aggregate, the region taken from the diagnostic's
   ``failing_region`` (never chosen by hand);
4. the depth ladder [1024] x 2..5 on the final aggregate;
5. robustness of the final student (mass x1.2 / x1.4, payload 0.10 / 0.25 kg) beside the
   nominal and the estimator-gated teacher;
6. the gated estimator teacher distilled into students with and without a history, trained on
   perturbed plants, scored on the robustness step's goals (``history_student.py``);
7. the 3-D rollout figure of the final student.

``--scale small`` is what ran on the 2-core development machine (docs/results.md section 5
says which parts); ``paper`` uses ``profile=paper`` budgets.  Extra ``key=value`` arguments after
``--`` go to every train.py call (e.g. ``-- labeller.backend=ray``).  The supervised fits use a
CUDA GPU when one is present (``fit.device=auto``).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable

SCALES = {
    # demo episodes, episodes per round, label stride, epochs, eval episodes, round-eval episodes
    "small": dict(demo_episodes=400, dagger_episodes=300, label_stride=2, epochs=20,
                  eval_episodes=200, round_eval_episodes=100, rounds=3, ladder_epochs=10,
                  robust_episodes=100),
    "paper": dict(demo_episodes=3400, dagger_episodes=1000, label_stride=1, epochs=100,
                  eval_episodes=500, round_eval_episodes=500, rounds=6, ladder_epochs=100,
                  robust_episodes=500),
}


def budget(s: dict, rounds: int | None = None) -> list:
    return [f"budget.demo_episodes={s['demo_episodes']}",
            f"budget.dagger_episodes={s['dagger_episodes']}",
            f"budget.label_stride={s['label_stride']}", f"budget.epochs={s['epochs']}",
            f"budget.eval_episodes={s['eval_episodes']}", "budget.eval_seeds=[1000,2000]",
            f"budget.round_eval_episodes={s['round_eval_episodes']}",
            f"budget.dagger_rounds={s['rounds'] if rounds is None else rounds}"]


def train(run: Path, args: list, extra: list) -> list:
    return [PY, str(ROOT / "scripts" / "train.py"), "algo=dagger", "arm=n3", f"run_dir={run}",
            *args, *extra]


def steps(out: Path, scale: str, extra: list):
    """The campaign as (name, done-marker, command) triples, generated lazily: the hard-region
    step reads the diagnostic's region when it is reached (after the diagnostic step ran)."""
    s = SCALES[scale]
    fit = ["fit.lr_schedule=cosine", "fit.select=last"]
    nar1, nar2 = out / "narrow_256", out / "narrow_1024"
    wid, hard = out / "widened", out / "widened_hard"
    yield ("narrow BC + 2 rounds [256,256]", nar1 / "summary.json",
           train(nar1, ["task=narrow", "student.widths=[256,256]", "student.encode=none",
                        "fit.w_h=0.0", *fit, *budget(s, 2)], extra))
    yield ("narrow round 3 [1024,1024] + w_h=6", nar2 / "summary.json",
           train(nar2, ["task=narrow", "student.widths=[1024,1024]", "student.encode=none",
                        "fit.w_h=6.0", *fit, *budget(s, 1),
                        f"algo.dataset_in={nar1 / 'data' / 'aggregate'}"], extra))
    yield ("widened [1024]x3 sin/cos, uniform rounds", wid / "summary.json",
           train(wid, ["task=widened", "fit.w_h=6.0", "fit.lr_schedule=cosine",
                       "fit.select=success", *budget(s)], extra))
    diag = out / "widened_diagnostic.json"
    yield ("diagnostic of the widened student", diag,
           [PY, str(ROOT / "scripts" / "evaluate.py"), f"policy={wid / 'export' / 'student.pt2'}",
            "task=widened", f"episodes={s['eval_episodes']}", "seed=3000", "diagnose=true",
            f"out={diag}"])
    region = diagnosed_region(diag)
    hr = "null" if not region else json.dumps(region, separators=(",", ":")).replace('"', "")
    yield ("hard-region rounds (region from the diagnostic)", hard / "summary.json",
           train(hard, ["task=widened", "fit.w_h=6.0", "fit.lr_schedule=cosine",
                        "fit.select=success", *budget(s, 2), f"algo.hard_region={hr}",
                        f"algo.dataset_in={wid / 'data' / 'aggregate'}"], extra))
    yield ("depth ladder [1024] x 2..5", out / "depth_ladder.json",
           [PY, str(ROOT / "scripts" / "experiments" / "depth_ladder.py"), "--run-dir", str(hard),
            "--depths", "2", "3", "4", "5", "--epochs", str(s["ladder_epochs"]),
            "--episodes", str(s["eval_episodes"]), "--json", str(out / "depth_ladder.json")])
    yield ("robustness of the final student", out / "robustness_n3.json",
           [PY, str(ROOT / "scripts" / "experiments" / "robustness.py"), "--policy",
            str(hard / "export" / "student.pt2"), "--n", "3", "--task", "widened",
            "--episodes", str(s["robust_episodes"]), "--seeds", "1000", "2000",
            "--out", str(out / "robustness_n3.json")])
    yield ("estimator teacher distilled into history students", out / "history_student_n3.json",
           [PY, str(ROOT / "scripts" / "experiments" / "history_student.py"), "--n", "3",
            "--out", str(out / "history"), "--scale", scale, "--variants", "h1:1:1", "h5:5:4",
            "h5s:5:4:states", "--teacher-from", str(out / "robustness_n3.json"),
            "--json", str(out / "history_student_n3.json"), *(["--", *extra] if extra else [])])
    yield ("3-D rollout figure", out / "rollout3d_n3.png",
           [PY, str(ROOT / "scripts" / "experiments" / "figures.py"), "rollout3d", "--policy",
            str(hard / "export" / "student.pt2"), "--n", "3", "--seed", "1000",
            "--out", str(out / "rollout3d_n3")])


def diagnosed_region(path: Path) -> dict | None:
    """``failing_region`` of an evaluate.py ``diagnose=true`` JSON (None if it names none)."""
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    return (d.get("diagnostic") or {}).get("failing_region") or None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="campaign directory (one run per step)")
    ap.add_argument("--scale", choices=sorted(SCALES), default="paper")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for name, marker, cmd in steps(out, a.scale, extra):
        if name.startswith("hard-region") and not a.dry_run \
                and diagnosed_region(out / "widened_diagnostic.json") is None:
            print(f"[campaign] {name}: the diagnostic names no failing region; skipped",
                  file=sys.stderr)
            continue
        line = shlex.join(cmd)
        if a.dry_run:
            print(line)
            continue
        if marker.exists():
            print(f"[campaign] {name}: done ({marker})", file=sys.stderr)
            continue
        print(f"[campaign] {name}:\n  {line}", file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True)
        done.append(name)
    print(json.dumps({"out": str(out), "scale": a.scale, "ran": done}))


if __name__ == "__main__":
    main()
