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

__all__ = ["ISA_FLAGS", "cpu_info", "parse_cpuinfo"]

ISA_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_bf16", "avx512_bf16")
CPUINFO = "/proc/cpuinfo"


def parse_cpuinfo(text: str) -> dict:
    """``/proc/cpuinfo`` text -> {"model", "vendor", "physical_cores", "flags" (a set)}.

    The model and flags are the first processor's (``model name`` / ``flags`` on x86,
    ``Hardware`` / ``Processor`` / ``cpu model`` / ``Features`` elsewhere); physical cores count
    the distinct (``physical id``, ``core id``) pairs, ``None`` where the file has none."""
    model = vendor = None
    flags = None
    cores = set()
    phys = None
    for line in text.splitlines():
        key, sep, val = line.partition(":")
        if not sep:
            continue
        key, val = key.strip().lower(), val.strip()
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
            "flags": flags}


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
        parsed = {"model": None, "vendor": None, "physical_cores": None, "flags": None}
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
            "isa": isa, "bf16_fast": bool(bf16), "source": source}
    return tuple(info.items())


def cpu_info(path: str = CPUINFO) -> dict:
    """This machine's CPU, JSON-ready:

    ``model`` (e.g. "AMD EPYC"), ``vendor`` (e.g. "AuthenticAMD"; None if not known),
    ``machine`` (``platform.machine()``), ``logical_cpus`` (``os.cpu_count()``),
    ``usable_cpus`` (the CPUs this process may run on, ``os.sched_getaffinity``; else
    ``logical_cpus``), ``physical_cores`` (None if not known), ``isa``: {flag: bool, or None
    where the flags could not be read} for ``ISA_FLAGS``, ``bf16_fast`` (native bf16: AMX or
    AVX512-BF16 by the flags, oneDNN's check without them), ``source`` (the file read, or
    ``"platform"``).  ``path``: another cpuinfo file (tests)."""
    info = dict(_static(str(path)))
    info["isa"] = dict(info["isa"])
    logical = os.cpu_count()
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = logical
    ordered = {k: info[k] for k in ("model", "vendor", "machine")}
    ordered.update(logical_cpus=logical, usable_cpus=usable, physical_cores=info["physical_cores"],
                   isa=info["isa"], bf16_fast=info["bf16_fast"], source=info["source"])
    return ordered
