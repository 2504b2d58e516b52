"""hybridrl.sysinfo.cpu_info: the CPU stamped as ``"cpu"`` into every benchmark JSON and run
summary (issue 22 item 2).  Its fields and types, its flags against /proc/cpuinfo read here
independently, the fallback without the file, and one benchmark's JSON carrying it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from hybridrl.sysinfo import ISA_FLAGS, core_generation, cpu_info, parse_cpuinfo
from scriptload import load_script

WANTED = {"avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_bf16", "avx512_bf16"}


def test_fields_and_types():
    info = cpu_info()
    assert set(ISA_FLAGS) == WANTED and set(info["isa"]) == WANTED
    assert isinstance(info["model"], str) and info["model"]
    assert info["vendor"] is None or isinstance(info["vendor"], str)
    assert info["logical_cpus"] == os.cpu_count()
    assert isinstance(info["usable_cpus"], int) and 1 <= info["usable_cpus"] <= info["logical_cpus"]
    if hasattr(os, "sched_getaffinity"):
        assert info["usable_cpus"] == len(os.sched_getaffinity(0))
    cores = info["physical_cores"]
    assert cores is None or (isinstance(cores, int) and 1 <= cores <= info["logical_cpus"])
    assert all(v is None or isinstance(v, bool) for v in info["isa"].values())
    assert isinstance(info["bf16_fast"], bool)
    assert json.loads(json.dumps(info)) == info  # JSON-ready as it is
    info["isa"]["avx2"] = "changed"  # a caller's copy: the next call is unaffected
    assert cpu_info()["isa"]["avx2"] in (True, False, None)


@pytest.mark.skipif(not Path("/proc/cpuinfo").exists(), reason="no /proc/cpuinfo")
def test_flags_agree_with_proc_cpuinfo():
    text = Path("/proc/cpuinfo").read_text()
    lines = [ln for ln in text.splitlines() if ln.split(":")[0].strip() in ("flags", "Features")]
    info = cpu_info()
    assert info["source"] == "/proc/cpuinfo"
    flags = set(lines[0].split(":", 1)[1].split()) if lines else set()
    if not lines:
        assert all(v is None for v in info["isa"].values())
        return
    assert info["isa"] == {k: k in flags for k in WANTED}
    assert info["bf16_fast"] == ("amx_bf16" in flags or "avx512_bf16" in flags)
    names = [ln.split(":", 1)[1].strip() for ln in text.splitlines()
             if ln.split(":")[0].strip() == "model name"]
    if names:
        assert info["model"] == names[0]


def test_fit_precision_auto_uses_the_same_detection():
    from hybridrl.algos.fitting import cpu_has_bf16

    assert cpu_has_bf16() is cpu_info()["bf16_fast"]


def test_fallback_without_cpuinfo_never_raises(tmp_path):
    info = cpu_info(str(tmp_path / "no_such_cpuinfo"))
    assert info["source"] == "platform"
    assert isinstance(info["model"], str) and info["model"]
    assert all(v is None for v in info["isa"].values())  # not read: unknown, not "absent"
    assert isinstance(info["bf16_fast"], bool) and info["logical_cpus"] == os.cpu_count()


def test_parse_two_sockets_and_arm(tmp_path):
    x86 = "".join(
        f"processor\t: {i}\nvendor_id\t: GenuineIntel\nmodel name\t: Intel Xeon 8480+\n"
        f"physical id\t: {i // 4}\ncore id\t\t: {(i // 2) % 2}\n"
        "flags\t\t: fpu avx2 avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile\n\n"
        for i in range(8))
    r = parse_cpuinfo(x86)
    assert r["model"] == "Intel Xeon 8480+" and r["vendor"] == "GenuineIntel"
    assert r["physical_cores"] == 4  # 2 sockets x 2 cores x 2 threads
    assert {"avx2", "avx512_bf16", "amx_bf16"} <= r["flags"] and "avx_vnni" not in r["flags"]
    path = tmp_path / "cpuinfo"
    path.write_text(x86)
    info = cpu_info(str(path))
    assert info["isa"] == {"avx2": True, "avx512f": True, "avx512_vnni": True, "avx_vnni": False,
                           "amx_bf16": True, "avx512_bf16": True} and info["bf16_fast"] is True
    arm = ("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd aes bf16\n"
           "CPU implementer\t: 0x41\n\nHardware\t: BCM2835\n")
    r = parse_cpuinfo(arm)
    assert r["model"] == "BCM2835" and r["vendor"] == "0x41" and r["physical_cores"] is None
    arm_path = tmp_path / "cpuinfo_arm"
    arm_path.write_text(arm)
    info = cpu_info(str(arm_path))
    assert not any(info["isa"].values()) and info["bf16_fast"] is False


def test_bench_fit_json_says_its_cpu(capsys):
    bench_fit = load_script("scripts/bench_fit.py", "bench_fit_under_test")
    rc = bench_fit.main(["arm=n1", "widths=[8]", "batch=16", "steps=1", "repeats=1", "threads=[1]",
                         "precisions=[fp32]"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["cpu"] == cpu_info()
    assert out["fp32_samples_per_s"] > 0


def test_run_summary_line_names_the_cpu():
    train = load_script("scripts/train.py", "train_under_test_sysinfo")
    text = train.human_summary({"algo": "bc", "arm": 2, "wall_seconds": 61.0, "run_dir": "r",
                                "cpu": cpu_info()})
    assert f"1 min 1 s on {cpu_info()['model']}, {cpu_info()['usable_cpus']} CPUs" in text


def test_amd_core_generation_from_family_and_model(tmp_path):
    """A VM's model name is often only "AMD EPYC": the family / model numbers name the core."""
    text = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\n"
            "model name\t: AMD EPYC\ncpu MHz\t\t: 1996.249\nflags\t\t: fpu avx2\n\n")
    path = tmp_path / "cpuinfo"
    path.write_text(text)
    info = cpu_info(str(path))
    assert (info["family"], info["model_number"], info["mhz"]) == (23, 1, 1996.249)
    assert info["core"] == "Zen / Zen+"
    assert core_generation("AuthenticAMD", 25, 0x01) == "Zen 3"
    assert core_generation("AuthenticAMD", 23, 0x31) == "Zen 2"
    assert core_generation("AuthenticAMD", 25, 0x11) == "Zen 4"
    assert core_generation("GenuineIntel", 6, 143) is None
    assert core_generation("AuthenticAMD", 99, 0) is None
