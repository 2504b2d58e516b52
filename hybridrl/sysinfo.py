"""The machine a figure was measured on: ``cpu_info()``, stamped as ``"cpu"`` into every benchmark
JSON and run summary (issue 22 item 2, "every figure says its CPU").

On Linux everything comes from ``/proc/cpuinfo`` (model, vendor, physical cores, the flags of the
first processor); the instruction-set flags are the ones that move this project's timings:
``avx2``, ``avx512f``, ``avx512_vnni`` / ``avx_vnni`` (int8 dot products, the quantized
students), ``amx_bf16`` / ``avx512_bf16`` (native bf16, ``fit.precision=auto``).  Elsewhere (or
when the file cannot be read) the model is ``platform.processor()`` (or ``platform.machine()``),
the flags are ``None`` (not known, which is not "absent") and ``bf16_fast`` is oneDNN's own
check.  ``cpu_info`` never raises and never prints.
"""

from __future__ import annotations

import functools
import os
import platform

__all__ = ["ISA_FLAGS", "core_generation", "cpu_info", "cpu_label", "parse_cpuinfo", "provenance"]

ISA_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_bf16", "avx512_bf16")
CPUINFO = "/proc/cpuinfo"


# AMD's x86 family / model numbers -> core generation (AMD's processor programming references;
# a virtual machine's model name is often only "AMD EPYC", and Zen 1 at 2 GHz runs 256-bit
# vector code at half the rate of Zen 3, so the generation moves every timing).  Intel's model
# numbers are too many to map; its model name says the generation.
_AMD_CORES = ((23, 0x00, 0x2f, "Zen / Zen+"), (23, 0x30, 0xff, "Zen 2"),
              (25, 0x00, 0x0f, "Zen 3"), (25, 0x20, 0x5f, "Zen 3"), (25, 0x10, 0x1f, "Zen 4"),
              (25, 0x60, 0xaf, "Zen 4"), (26, 0x00, 0xff, "Zen 5"))


def core_generation(vendor, family, model):
    """AMD core generation for (vendor_id, cpu family, model), e.g. "Zen / Zen+"; None when not
    known (Intel, another vendor, a number outside the table)."""
    if vendor != "AuthenticAMD" or family is None or model is None:
        return None
    for fam, lo, hi, name in _AMD_CORES:
        if family == fam and lo <= model <= hi:
            return name
    return None


def parse_cpuinfo(text: str) -> dict:
    """``/proc/cpuinfo`` text -> {"model", "vendor", "physical_cores", "flags" (a set),
    "family", "model_number", "mhz"} (the last three None where absent).

    The model and flags are the first processor's (``model name`` / ``flags`` on x86,
    ``Hardware`` / ``Processor`` / ``cpu model`` / ``Features`` elsewhere); physical cores count
    the distinct (``physical id``, ``core id``) pairs, ``None`` where the file has none."""
    model = vendor = None
    flags = None
    cores = set()
    phys = None
    nums = {"cpu family": None, "model": None, "cpu mhz": None}
    for line in text.splitlines():
        key, sep, val = line.partition(":")
        if not sep:
            continue
        key, val = key.strip().lower(), val.strip()
        if key in nums and nums[key] is None:
            try:
                nums[key] = float(val) if key == "cpu mhz" else int(val)
            except ValueError:
                pass
        if key == "processor" and not val.isdigit() and model is None:
            model = val or None  # ARM: "Processor : ARMv7 Processor rev 4"
        elif key in ("model name", "cpu model", "hardware") and model is None:
            model = val or None
        elif key in ("vendor_id", "cpu implementer") and vendor is None:
            vendor = val or None
        elif key in ("flags", "features") and flags is None:
            flags = set(val.split())
        elif key == "physical id":
            phys = val
        elif key == "core id":
            cores.add((phys, val))
    return {"model": model, "vendor": vendor, "physical_cores": len(cores) or None,
            "flags": flags, "family": nums["cpu family"], "model_number": nums["model"],
            "mhz": nums["cpu mhz"]}


def _onednn_bf16() -> bool:
    """oneDNN's check for native bf16 (the fallback where no flags can be read)."""
    try:
        import torch

        return bool(torch.backends.mkldnn.is_available()) and \
            hasattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported") and \
            bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:  # noqa: BLE001 - a figure's stamp must never fail the run
        return False


@functools.lru_cache(maxsize=4)
def _static(path: str) -> tuple:
    """What does not change while the process runs (the affinity may): a frozen dict's items."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            parsed = parse_cpuinfo(f.read())
        source = path
    except OSError:
        parsed = {"model": None, "vendor": None, "physical_cores": None, "flags": None,
                  "family": None, "model_number": None, "mhz": None}
        source = "platform"
    flags = parsed["flags"]
    if flags is None:  # no flags line: not known
        isa = {k: None for k in ISA_FLAGS}
        bf16 = _onednn_bf16()
    else:
        isa = {k: k in flags for k in ISA_FLAGS}
        bf16 = isa["amx_bf16"] or isa["avx512_bf16"]
    try:
        fallback_model = platform.processor() or platform.machine() or None
    except Exception:  # noqa: BLE001
        fallback_model = None
    info = {"model": parsed["model"] or fallback_model, "vendor": parsed["vendor"],
            "machine": platform.machine() or None, "physical_cores": parsed["physical_cores"],
            "isa": isa, "bf16_fast": bool(bf16), "source": source,
            "family": parsed["family"], "model_number": parsed["model_number"],
            "mhz": parsed["mhz"],
            "core": core_generation(parsed["vendor"], parsed["family"], parsed["model_number"])}
    return tuple(info.items())


def cpu_info(path: str = CPUINFO) -> dict:
    """This machine's CPU, JSON-ready:

    ``model`` (e.g. "AMD EPYC"), ``vendor`` (e.g. "AuthenticAMD"; None if not known),
    ``machine`` (``platform.machine()``), ``logical_cpus`` (``os.cpu_count()``),
    ``usable_cpus`` (the CPUs this process may run on, ``os.sched_getaffinity``; else
    ``logical_cpus``), ``physical_cores`` (None if not known), ``isa``: {flag: bool, or None
    where the flags could not be read} for ``ISA_FLAGS``, ``bf16_fast`` (native bf16: AMX or
    AVX512-BF16 by the flags, oneDNN's check without them), ``source`` (the file read, or
    ``"platform"``), ``family`` / ``model_number`` (x86 ``cpu family`` / ``model``), ``mhz``
    (the first processor's clock as the file gives it), ``core`` (AMD's core generation,
    ``core_generation``; None if not known).  ``path``: another cpuinfo file (tests)."""
    info = dict(_static(str(path)))
    info["isa"] = dict(info["isa"])
    logical = os.cpu_count()
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = logical
    ordered = {k: info[k] for k in ("model", "vendor", "machine")}
    ordered.update(logical_cpus=logical, usable_cpus=usable, physical_cores=info["physical_cores"],
                   isa=info["isa"], bf16_fast=info["bf16_fast"], source=info["source"],
                   family=info["family"], model_number=info["model_number"], mhz=info["mhz"],
                   core=info["core"])
    return ordered


def cpu_label(info: dict | None) -> str:
    """A table's name for the CPU of a ``cpu_info`` record, e.g. "AMD EPYC (Zen / Zen+, 2.0 GHz,
    AVX2 only)" or "Intel Xeon ... (AMX)"; "?" for none (a JSON written before the stamp)."""
    if not info or not info.get("model"):
        return "?"
    extra = []
    if info.get("core"):
        extra.append(info["core"])
    if info.get("mhz"):
        extra.append(f"{info['mhz'] / 1e3:.1f} GHz")
    isa = info.get("isa") or {}
    if isa.get("amx_bf16"):
        extra.append("AMX")
    elif isa.get("avx512f"):
        extra.append("AVX-512")
    elif isa.get("avx2"):
        extra.append("AVX2 only")
    return info["model"] + (f" ({', '.join(extra)})" if extra else "")


def _git_state(root) -> tuple:
    """(commit, dirty) of the git checkout at ``root``; (None, None) outside one or without git
    (never raises: a file's stamp must not fail the export)."""
    import subprocess

    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10)
        if commit.returncode != 0:
            return None, None
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                timeout=10)
        dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
        return commit.stdout.strip() or None, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


def provenance() -> dict:
    """What made a file, for an exported model's sidecar (issue 24): the project's git commit
    (and whether tracked files differed from it), the versions of Python, torch, numpy, onnx,
    ONNX Runtime and numba (None where not installed), the UTC time and the CPU
    (``cpu_label``)."""
    import datetime
    import importlib.metadata as md
    from pathlib import Path

    def version(dist):
        try:
            return md.version(dist)
        except md.PackageNotFoundError:
            return None

    commit, dirty = _git_state(Path(__file__).resolve().parents[1])
    return {"git_commit": commit, "git_dirty": dirty,
            "python": platform.python_version(),
            "versions": {d: version(d) for d in ("hybridrl", "torch", "numpy", "onnx",
                                                 "onnxruntime", "numba")},
            "created_utc": datetime.datetime.now(datetime.timezone.utc).strftime(
                "%Y-%m-%dT%H:%M:%SZ"),
            "cpu": cpu_label(cpu_info())}
