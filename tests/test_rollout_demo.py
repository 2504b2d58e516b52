"""scripts/rollout_demo.py: a tiny GIF (one goal, a few small frames) and the one-line refusal
of bad input.  The tiny case draws the committed N = 2 [512, 128] student on raw goals: the
N = 3 student's widened goals cost seconds of IK to sample (docs/figures/rollout_n3.gif is the
N = 3 run, its command at the top of the script)."""

import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image, ImageSequence

from hybridrl.config import BadInput
from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "models" / "n2_dagger_student_small.onnx"


@pytest.fixture(scope="module")
def demo():
    return load_script("scripts/rollout_demo.py", "rollout_demo_script")


def test_tiny_gif_has_the_planned_frames(demo, tmp_path):
    out = tmp_path / "sub" / "r.gif"  # the run directory is made
    res = demo.main([f"policy={POLICY}", "goals=1", "seed=1000", "fps=10", "speed=2",
                     "hold=0.3", "size=160", f"out={out}"])
    (ep,) = res["episodes"]
    stride, T = res["stride"], ep["steps"]
    assert stride == 40  # speed / (fps dt) = 2 / (10 * 0.005)
    drawn = len(range(0, T + 1, stride)) + (T % stride != 0)  # every 40th step and the last
    assert res["frames"] == drawn and res["grabbed"] == drawn + 3  # 0.3 s hold at 10 fps
    with Image.open(out) as im:
        assert im.size == (160, 160)
        assert im.n_frames == drawn  # Pillow merges the held repeats into the last frame
        durations = [f.info["duration"] for f in ImageSequence.Iterator(im)]
    assert durations == [100] * (drawn - 1) + [400]
    assert res["bytes"] == out.stat().st_size
    assert ep["outcome"] in ("settled", "collision", "diverged", "timeout")


@pytest.mark.parametrize("argv, name", [(["fps=0"], "fps=0"), (["out=a.png"], "out='a.png'"),
                                        (["goals=two"], "goals"), (["policy=teacher"], "teacher"),
                                        (["policy=/no/such.onnx"], "policy")])
def test_bad_values_are_refused_before_any_work(demo, argv, name, tmp_path, capsys):
    with pytest.raises(BadInput) as e:
        demo.main(argv)
    assert e.value.code == 2 and name in str(e.value) and "\n" not in str(e.value)
    assert str(e.value).startswith("rollout_demo.py: error: ")


def test_bad_key_exits_2_with_one_line(tmp_path):
    out = tmp_path / "never.gif"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "rollout_demo.py"), "colour=red",
                        f"out={out}"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "colour" in lines[0] and "unknown key" in lines[0]
    assert not out.exists()
