"""The N = 3 distillation campaign of the paper (Table "Three-segment arm") as one command.

    python scripts/experiments/n3_campaign.py out=runs/n3 scale=paper      # the full campaign
    python scripts/experiments/n3_campaign.py out=runs/n3 scale=small      # this machine's scale
    python scripts/experiments/n3_campaign.py out=runs/n3 dry_run=true     # print the steps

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

``scale=small`` is what ran on the 2-core development machine (docs/results.md section 5
says which parts); ``paper`` uses ``profile=paper`` budgets.  ``train=[key=value,...]`` goes to
every train.py call (e.g. ``train=[labeller.backend=ray]``; quote an item holding a comma:
``'train=["student.widths=[256,256]"]'``).  The supervised fits use a
CUDA GPU when one is present (``fit.device=auto``).
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from hybridrl.cli import run_main
from hybridrl.cli.args import creatable, key, parse
from hybridrl.config import ConfigError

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
           [PY, str(ROOT / "scripts" / "experiments" / "depth_ladder.py"), f"run_dir={hard}",
            "depths=[2,3,4,5]", f"epochs={s['ladder_epochs']}",
            f"episodes={s['eval_episodes']}", f"out={out / 'depth_ladder.json'}"])
    yield ("robustness of the final student", out / "robustness_n3.json",
           [PY, str(ROOT / "scripts" / "experiments" / "robustness.py"),
            f"policy={hard / 'export' / 'student.pt2'}", "arm=n3", "task=widened",
            f"episodes={s['robust_episodes']}", "seeds=[1000,2000]",
            f"out={out / 'robustness_n3.json'}"])
    yield ("estimator teacher distilled into history students", out / "history_student_n3.json",
           [PY, str(ROOT / "scripts" / "experiments" / "history_student.py"), "arm=n3",
            f"run_dir={out / 'history'}", f"scale={scale}",
            "variants=[h1:1:1,h5:5:4,h5s:5:4:states]",
            f"teacher_from={out / 'robustness_n3.json'}",
            f"out={out / 'history_student_n3.json'}", *([train_key(extra)] if extra else [])])
    yield ("3-D rollout figure", out / "rollout3d_n3.png",
           [PY, str(ROOT / "scripts" / "experiments" / "figures.py"), "figure=rollout3d",
            f"policy={hard / 'export' / 'student.pt2'}", "arm=n3", "seed=1000",
            f"out={out / 'rollout3d_n3'}"])


def train_key(extra: list) -> str:
    """``train=[...]``: overrides for train.py, each quoted (an item may hold a comma)."""
    return "train=[" + ",".join(f'"{e}"' for e in extra) + "]"


def diagnosed_region(path: Path) -> dict | None:
    """``failing_region`` of an evaluate.py ``diagnose=true`` JSON (None if it names none)."""
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    return (d.get("diagnostic") or {}).get("failing_region") or None


@dataclass
class Keys:
    out: Optional[str] = key(check=creatable, null="none: required",
                             allowed="the campaign directory (one run per step)", default=None)
    scale: str = key(choices=tuple(sorted(SCALES)), default="paper")
    dry_run: bool = key(default=False)
    train: list[str] = key(default=[], allowed="a list of train.py overrides key=value")


def _check(a: dict) -> None:
    if a["out"] is None:
        raise ConfigError("out: missing; allowed: the campaign directory, e.g. out=runs/n3")
    bad = [kv for kv in a["train"] if "=" not in str(kv)]
    if bad:
        raise ConfigError(f"train={a['train']!r}: {bad[0]!r} is not key=value")


def main(argv=None):
    a = parse("n3_campaign.py", Keys, argv, __doc__, _check)
    if a is None:
        return
    out, extra = Path(a["out"]), [str(e) for e in a["train"]]
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for name, marker, cmd in steps(out, a["scale"], extra):
        if name.startswith("hard-region") and not a["dry_run"] \
                and diagnosed_region(out / "widened_diagnostic.json") is None:
            print(f"[campaign] {name}: the diagnostic names no failing region; skipped",
                  file=sys.stderr)
            continue
        line = shlex.join(cmd)
        if a["dry_run"]:
            print(line)
            continue
        if marker.exists():
            print(f"[campaign] {name}: done ({marker})", file=sys.stderr)
            continue
        print(f"[campaign] {name}:\n  {line}", file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True)
        done.append(name)
    print(json.dumps({"out": str(out), "scale": a["scale"], "ran": done}))


if __name__ == "__main__":
    run_main(main)
