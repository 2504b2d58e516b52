"""The allowlist check of a ``.pt2`` archive (``check_pt2_archive``) that ``hybridrl.policy``
runs before ``torch.export.load``: only the members and formats this project writes pass, so
that loading a policy file never unpickles or evaluates anything from it."""

from __future__ import annotations

from pathlib import Path

import torch


class UnsafePolicyFile(ValueError):
    """A policy file whose loading would unpickle (run code from) part of it."""


# The members of a .pt2 archive as ``torch.export.save`` writes them for this project (torch
# 2.13, checked on every committed models/*.pt2): ``(pattern, kind)``, the pattern relative to
# the archive's top-level folder (``_pt2_allowlist`` anchors it there), the kind naming the
# format check of ``_pt2_check_member``.
_PT2_MEMBERS = (
    (r"archive_format", "archive_format"),  # b"pt2"
    (r"archive_version", "digits"),  # b"0"
    (r"byteorder", "byteorder"),  # b"little"
    (r"\.data/version", "digits"),  # the zip writer's format version, b"6\n"
    (r"\.data/serialization_id", "digits"),
    (r"models/model\.json", "program"),  # the serialized ExportedProgram
    (r"data/weights/model_weights_config\.json", "weights_config"),
    (r"data/weights/weight_\d+", "raw"),  # a tensor's storage, raw bytes
    (r"data/constants/model_constants_config\.json", "constants_config"),
    (r"data/constants/tensor_\d+", "raw"),
    (r"data/sample_inputs/model\.pt", "sample_inputs"),  # torch.save of ((tensors,), {})
    (r"extra/metadata\.json", "json"),  # export(..., metadata)
)
_PT2_REQUIRED = ("archive_format", "archive_version", "models/model.json",
                 "data/weights/model_weights_config.json",
                 "data/constants/model_constants_config.json", "data/sample_inputs/model.pt")
_PT2_ALLOWED = ("allowed: <folder>/{archive_format, archive_version, byteorder, .data/version, "
                ".data/serialization_id, models/model.json, "
                "data/weights/model_weights_config.json, data/weights/weight_<n>, "
                "data/constants/model_constants_config.json, data/constants/tensor_<n>, "
                "data/sample_inputs/model.pt, extra/metadata.json}, each once and stored "
                "uncompressed; tensors as raw bytes (use_pickle false), sample inputs plain "
                "tensors, the program's names, operators (torch.ops.aten), shape expressions "
                "and guards in the forms torch.export writes")
_PT2_COMPILED = ("data/aotinductor/", "data/executorch/", "data/mtia")
_PT2_COMPILED_SUFFIXES = (".so", ".dll", ".dylib", ".pyd", ".cubin", ".ptx", ".hsaco")


def _pt2_allowlist(root: str) -> list:
    import re

    return [(re.compile(re.escape(root) + "/" + p), kind) for p, kind in _PT2_MEMBERS]


def _pt2_refuse(path, member, reason: str) -> "UnsafePolicyFile":
    reason = " ".join(str(reason).split())  # one line, whatever the reason quotes
    return UnsafePolicyFile(f"{path}: refused member {member!r}: {reason}; {_PT2_ALLOWED}")


def _pt2_unlisted_reason(rel: str) -> str:
    """Why a member outside the allowlist is refused, for the members torch.export.load reads."""
    base = rel.rsplit("/", 1)[-1]
    if rel.startswith(_PT2_COMPILED) or rel.endswith(_PT2_COMPILED_SUFFIXES):
        return "contains compiled code (an AOTInductor / ExecuTorch package); not loaded, " \
               "since loading would run it"
    if rel.startswith(("data/weights/", "data/constants/")) and rel.endswith(".pt"):
        return "legacy pickled payload (torch.export.load would unpickle it); re-export it"
    if base.startswith(("custom_obj_", "opaque_obj_")):
        return "a pickled custom or opaque object (torch.export.load would unpickle it)"
    if rel.startswith("data/sample_inputs/") or rel.startswith("models/"):
        return "a second program (only the program 'model' is written)"
    return "not a member of the archives this project writes"


def _pt2_zip_offsets_ok(f, size: int) -> bool:
    """True when the zip's central directory lies where its end record says (no data before
    the archive, no second directory): Python's zipfile shifts every offset by any difference,
    torch's reader (miniz) does not, so the two could read different bytes for one name."""
    import struct

    tail_len = min(size, 22 + 65535)
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    if tail[-22:-18] == b"PK\x05\x06" and tail[-2:] == b"\0\0":  # no comment: as Python reads
        pos = len(tail) - 22
    else:
        pos = tail.rfind(b"PK\x05\x06")
    if pos < 0 or len(tail) - pos < 22:
        return False
    eocd = size - tail_len + pos
    if pos >= 20 and tail[pos - 20:pos - 16] == b"PK\x06\x07":  # zip64: locator, record
        (end,) = struct.unpack("<Q", tail[pos - 12:pos - 4])
        if end != eocd - 20 - 56:  # Python reads the record there, miniz where the locator says
            return False
        f.seek(end)
        rec = f.read(56)
        if len(rec) < 56 or rec[:4] != b"PK\x06\x06":
            return False
        cd_size, cd_offset = struct.unpack("<QQ", rec[40:56])
    else:
        end = eocd
        cd_size, cd_offset = struct.unpack("<II", tail[pos + 12:pos + 20])
    return cd_offset + cd_size == end


def _pt2_is_pickle_or_zip(data: bytes) -> bool:
    """A payload that is a pickle (PROTO 2-5 and a well-formed opcode stream to its STOP) or a
    zip (torch.save's format).  Raw tensor bytes start with any byte, b'\\x80' included, so a
    first byte alone does not decide it."""
    import io
    import pickletools

    if data[:4] == b"PK\x03\x04":
        return True
    if data[:1] == b"\x80" and data[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        try:
            pickletools.dis(io.BytesIO(data), out=io.StringIO())  # parses, runs nothing
        except Exception:  # noqa: BLE001 - not a well-formed pickle: raw bytes
            return False
        return True
    return False


def _pt2_payload_config(cfg, prefix: str) -> set:
    """The entries of a weights or constants config (``{"config": {fqn: PayloadMeta}}``) as the
    project writes them: plain tensors stored raw (``use_pickle`` false, ``path_name``
    ``<prefix><n>``, a tensor_meta).  -> the path names; ValueError naming the entry if not."""
    import re

    if not (isinstance(cfg, dict) and set(cfg) == {"config"} and isinstance(cfg["config"], dict)):
        raise ValueError('not a payload config {"config": {...}}')
    names = set()
    for fqn, entry in cfg["config"].items():
        ok = (isinstance(entry, dict)
              and set(entry) <= {"path_name", "is_param", "use_pickle", "tensor_meta"}
              and entry.get("use_pickle") is False and isinstance(entry.get("tensor_meta"), dict)
              and isinstance(entry.get("path_name"), str)
              and re.fullmatch(re.escape(prefix) + r"\d+", entry["path_name"]))
        if not ok:
            raise ValueError(f"{fqn!r} is stored as a pickled or custom object "
                             f"(path_name {entry.get('path_name') if isinstance(entry, dict) else None!r}, "
                             f"use_pickle {entry.get('use_pickle') if isinstance(entry, dict) else None!r}); "
                             "only plain tensors are loaded")
        names.add(entry["path_name"])
    return names


_PT2_PICKLE_GLOBALS = {"torch._utils _rebuild_tensor_v2", "collections OrderedDict"} | {
    f"torch {t}Storage" for t in ("Float", "Double", "Half", "BFloat16", "Long", "Int", "Short",
                                  "Char", "Byte", "Bool")}
_PT2_PICKLE_OPS = {"PROTO", "FRAME", "GLOBAL", "BINPERSID", "BINPUT", "LONG_BINPUT", "MEMOIZE",
                   "BINGET", "LONG_BINGET", "BININT", "BININT1", "BININT2", "LONG1", "BINFLOAT",
                   "BINUNICODE", "SHORT_BINUNICODE", "EMPTY_DICT", "EMPTY_TUPLE", "EMPTY_LIST",
                   "MARK", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3", "NEWFALSE", "NEWTRUE", "NONE",
                   "REDUCE", "SETITEM", "SETITEMS", "APPEND", "APPENDS", "STOP"}


def _pt2_leaves(obj):
    if isinstance(obj, (tuple, list)):
        for v in obj:
            yield from _pt2_leaves(v)
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _pt2_leaves(v)
    else:
        yield obj


def _pt2_sample_inputs(data: bytes) -> None:
    """The sample inputs as the project writes them: a torch.save zip of ((tensors...), {})
    whose pickle names only tensor-rebuilding globals, and which loads with weights_only=True
    (torch.export.load retries a failing safe load with weights_only=False)."""
    import io
    import pickletools
    import re
    import zipfile

    if data[:4] != b"PK\x03\x04":
        raise ValueError("not a torch.save archive")
    with zipfile.ZipFile(io.BytesIO(data)) as inner:
        infos = inner.infolist()
        roots = {i.filename.split("/", 1)[0] for i in infos}
        if len(roots) != 1 or any(
                i.compress_type != zipfile.ZIP_STORED or not re.fullmatch(
                    r"[A-Za-z0-9_.\-]+/(?:data\.pkl|\.format_version|\.storage_alignment|"
                    r"byteorder|version|\.data/serialization_id|data/\d+)", i.filename)
                for i in infos):
            raise ValueError(f"unexpected members {sorted(i.filename for i in infos)[:8]}")
        pkl = inner.read(f"{roots.pop()}/data.pkl")
    for op, arg, _ in pickletools.genops(pkl):
        if op.name not in _PT2_PICKLE_OPS:
            raise ValueError(f"pickle opcode {op.name}")
        if op.name == "GLOBAL" and arg not in _PT2_PICKLE_GLOBALS:
            raise ValueError(f"pickle global {arg!r}")
    obj = torch.load(io.BytesIO(data), weights_only=True)
    if not (isinstance(obj, tuple) and len(obj) == 2 and isinstance(obj[0], tuple)
            and isinstance(obj[1], dict)
            and all(type(t) is torch.Tensor for t in _pt2_leaves(obj))):
        raise ValueError("not ((tensors...), {})")


_PT2_SYM_CALLS = {"Symbol", "Integer", "Mul", "Add", "FloorDiv", "CleanDiv", "Mod", "PythonMod",
                  "ModularIndexing", "CeilToInt", "FloorToInt", "Max", "Min", "Eq", "Ne", "Lt",
                  "Le", "Gt", "Ge", "And", "Or", "Not"}
_PT2_SYM_KWARGS = {"positive", "integer", "nonnegative", "negative", "real", "finite"}


def _pt2_sym_expr_ok(s: str) -> bool:
    """A shape expression as torch.export writes it (sympy's srepr: ``Symbol('s79',
    positive=True, integer=True)``, ``Mul(Integer(2), Symbol(...))``).  torch.export.load
    hands it to ``sympy.sympify``, which evaluates it as Python, so only these calls, their
    keywords, quoted symbol names, integers (at most 20 digits) and arithmetic are accepted."""
    import re

    token = re.compile(r"\s*(?:(?P<id>[A-Za-z_][A-Za-z0-9_]*)|(?P<num>[0-9]{1,20})(?![0-9A-Za-z_])"
                       r"|(?P<str>'[A-Za-z_][A-Za-z0-9_]*')|(?P<op>[(),=*+/-]))")
    toks, pos = [], 0
    while pos < len(s):
        m = token.match(s, pos)
        if m is None:
            if s[pos:].strip():
                return False
            break
        toks.append((m.lastgroup, m.group(m.lastgroup)))
        pos = m.end()
    for i, (kind, t) in enumerate(toks):
        if kind != "id":
            continue
        nxt = toks[i + 1][1] if i + 1 < len(toks) else ""
        if nxt == "(":
            ok = t in _PT2_SYM_CALLS
        elif nxt == "=":
            ok = t in _PT2_SYM_KWARGS
        else:
            ok = t in ("True", "False") or re.fullmatch(r"[a-z]+[0-9]+", t) is not None
        if not ok:
            return False
    return bool(toks)


def _pt2_guard_ok(s: str) -> bool:
    """A guard as torch.export writes it (``L['obs'].size()[0] == L['carry'].size()[0]``);
    ``ExportedProgram.module()`` pastes it into Python source and runs it, so only sizes and
    strides of the named inputs, integers, arithmetic and comparisons are accepted."""
    import re

    return re.fullmatch(r"(?:\s+|L\['[A-Za-z_][A-Za-z0-9_]*'\]\.(?:size|stride)\(\)\[\d+\]"
                        r"|\d+|==|!=|<=|>=|<|>|//|[-+*%()]|\b(?:and|or|not)\b)*", s) is not None


def _pt2_treespec_ok(s) -> bool:
    """A pytree spec (a JSON string): its type names and context keys, which the unlifted
    module's code generation pastes into Python source, must be plain names."""
    import json
    import re

    try:
        stack = [json.loads(s)]
    except (TypeError, ValueError):
        return False
    while stack:
        o = stack.pop()
        if isinstance(o, dict):
            for k, v in o.items():
                if k == "context" and isinstance(v, str):
                    try:
                        v = json.loads(v)
                    except ValueError:
                        return False
                stack.append(v)
                if not re.fullmatch(r"[A-Za-z0-9_]+", k):
                    return False
        elif isinstance(o, list):
            stack.extend(o)
        elif isinstance(o, str) and not re.fullmatch(r"[A-Za-z0-9_.]*", o):
            return False
    return True


def _pt2_program(prog) -> None:
    """The serialized ExportedProgram (models/model.json) as the project writes it.  Besides
    pickles, torch.export.load and ``.module()`` turn three kinds of its strings into Python
    code: shape expressions (``sympy.sympify``), guards (``exec``) and the names that FX's code
    generation writes into the module's source (node and argument names, pytree keys).  Each
    string must have the form torch.export gives it; node targets must be ATen operators.
    ValueError naming the first string that does not."""
    import re

    ident = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
    word = re.compile(r"[A-Za-z0-9_.\-]*")  # FQNs, enum and device names, "Infinity"
    text = re.compile(r"[^\x00-\x1f\x7f-\x9f]*")  # no line breaks (a comment could end)
    trace = re.compile(r"[^\x00-\x09\x0b-\x1f\x7f-\x9f]*")  # "\n" only
    target = re.compile(r"torch\.ops\.aten\.[A-Za-z0-9_]+\.[A-Za-z0-9_]+|_operator\.getitem")
    rules = {"name": ident, "as_name": ident, "forward_arg_names": ident, "as_string": text,
             "nn_module_stack": text, "torch_fn": text, "torch_version": text,
             "stack_trace": trace}
    if not isinstance(prog, dict):
        raise ValueError("not a serialized ExportedProgram")
    stack = [(prog, "")]
    while stack:
        o, key = stack.pop()
        if isinstance(o, dict):
            is_node = "target" in o and "inputs" in o and "outputs" in o
            for k, v in o.items():
                if not word.fullmatch(k):
                    raise ValueError(f"key {k[:80]!r}")
                if k in ("as_custom_obj", "as_operator"):
                    raise ValueError(f"an {k} argument (custom objects and operator arguments "
                                     "are not written by this project)")
                if is_node and k == "target":
                    if not (isinstance(v, str) and target.fullmatch(v)):
                        raise ValueError(f"node target {str(v)[:80]!r} (only torch.ops.aten "
                                         "operators)")
                elif k == "expr_str":
                    if not (isinstance(v, str) and _pt2_sym_expr_ok(v)):
                        raise ValueError(f"shape expression {str(v)[:80]!r}")
                elif k == "guards_code":
                    bad = [g for g in (v if isinstance(v, list) else [v])
                           if not (isinstance(g, str) and _pt2_guard_ok(g))]
                    if bad:
                        raise ValueError(f"guard {str(bad[0])[:80]!r}")
                elif k in ("in_spec", "out_spec"):
                    if not _pt2_treespec_ok(v):
                        raise ValueError(f"{k} {str(v)[:80]!r}")
                else:
                    stack.append((v, k))
        elif isinstance(o, list):
            stack.extend((v, key) for v in o)
        elif isinstance(o, str) and not rules.get(key, word).fullmatch(o):
            raise ValueError(f"{key} {o[:80]!r}")


def _pt2_check_member(kind: str, data: bytes):
    """The format check of one allowlisted member; -> the parsed JSON for the configs.
    ValueError (or a JSON / zip / pickle parse error) when the member is not as written."""
    import json
    import re

    if kind == "archive_format":
        if data != b"pt2":
            raise ValueError(f"archive format {data[:20]!r}, not b'pt2'")
    elif kind == "digits":
        if not re.fullmatch(rb"\d{1,64}\n?", data):
            raise ValueError(f"{data[:20]!r} is not a number")
    elif kind == "byteorder":
        if data not in (b"little", b"big"):
            raise ValueError(f"byte order {data[:20]!r}")
    elif kind == "raw":
        if _pt2_is_pickle_or_zip(data):
            raise ValueError("a tensor file holds a pickle or zip, not raw tensor bytes")
    elif kind == "sample_inputs":
        _pt2_sample_inputs(data)
    else:
        obj = json.loads(data.decode("utf-8"))
        if kind == "program":
            _pt2_program(obj)
        elif kind == "weights_config":
            return _pt2_payload_config(obj, "weight_")
        elif kind == "constants_config":
            return _pt2_payload_config(obj, "tensor_")
    return None


def check_pt2_archive(path) -> None:
    """Refuse a ``.pt2`` archive that is not one this project writes, before
    ``torch.export.load`` reads any of it: an allowlist of members and of their formats.

    Every member of the zip must be one of (``<folder>`` the archive's top-level folder, which
    all members share; each name once, case-insensitively, and stored uncompressed):

    ``<folder>/archive_format`` (``pt2``), ``<folder>/archive_version``, ``<folder>/byteorder``,
    ``<folder>/.data/version``, ``<folder>/.data/serialization_id`` (short ASCII values);
    ``<folder>/models/model.json`` (the program: JSON whose names, ATen-only node targets,
    shape expressions and guards have the forms torch.export writes; torch.export.load
    evaluates the shape expressions with sympy and ``.module()`` runs the guards and the
    generated code as Python); ``<folder>/data/weights/model_weights_config.json`` and
    ``<folder>/data/constants/model_constants_config.json`` (JSON whose entries are plain
    tensors: ``use_pickle`` false, ``path_name`` ``weight_<n>`` / ``tensor_<n>``);
    ``<folder>/data/weights/weight_<n>`` and ``<folder>/data/constants/tensor_<n>`` (raw tensor
    bytes, each named by its config, none a pickle or zip); ``<folder>/data/sample_inputs/
    model.pt`` (torch.save of plain tensors: its pickle names only tensor-rebuilding globals and
    it loads with ``weights_only=True``, since torch falls back to ``weights_only=False``);
    ``<folder>/extra/metadata.json`` (JSON).  The first six of these must be present.

    Anything else is refused with ``UnsafePolicyFile``, one line naming the file, the member
    and what is allowed: among others what torch.export.load would unpickle (payloads marked
    ``use_pickle``, ``custom_obj_*`` / ``opaque_obj_*`` constants, legacy ``.pt`` weights, the
    pre-2.8 top-level layout), compiled code it would load (``data/aotinductor/``, ``.so``), a
    second program, members outside the folder, and a zip whose directory is not where its end
    record says (which torch's reader and Python's would read differently).  A new member or
    format in a later torch is refused until it is added here.
    """
    import re
    import zipfile

    path = Path(path)
    try:
        z = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise UnsafePolicyFile(f"{path} is not a torch.export archive (.pt2): "
                               f"{' '.join(str(e).split())}") from None
    with z:
        infos = z.infolist()
        if not infos:
            raise UnsafePolicyFile(f"{path} is not a torch.export archive (.pt2): no members")
        with open(path, "rb") as f:
            if not _pt2_zip_offsets_ok(f, path.stat().st_size):
                raise _pt2_refuse(path, infos[0].filename, "the zip's central directory is "
                                  "not where its end record says (data before the archive, or "
                                  "a second directory)")
        first = infos[0].filename
        root = first.split("/", 1)[0] if "/" in first else ""
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", root) or root in (".", ".."):
            raise _pt2_refuse(path, first, "not in an archive folder <folder>/ (the pre-2.8 "
                              "layout, whose state dict torch.export.load would unpickle)")
        allow = _pt2_allowlist(root)
        seen: set[str] = set()
        kinds: dict[str, str] = {}
        for info in infos:
            n = info.filename
            if n.lower() in seen:
                raise _pt2_refuse(path, n, "the name occurs twice (torch's reader matches "
                                  "names case-insensitively)")
            seen.add(n.lower())
            if not n.startswith(root + "/"):
                raise _pt2_refuse(path, n, f"outside the archive folder {root}/")
            kind = next((k for rx, k in allow if rx.fullmatch(n)), None)
            if kind is None:
                raise _pt2_refuse(path, n, _pt2_unlisted_reason(n[len(root) + 1:]))
            if info.compress_type != zipfile.ZIP_STORED or info.flag_bits & 0x1 \
                    or info.file_size != info.compress_size:
                raise _pt2_refuse(path, n, "compressed or encrypted (torch.export.save stores "
                                  "members uncompressed)")
            kinds[n] = kind
        for rel in _PT2_REQUIRED:
            if f"{root}/{rel}" not in kinds:
                raise _pt2_refuse(path, f"{root}/{rel}", "missing")
        referenced = {}
        for n, kind in kinds.items():
            try:
                parsed = _pt2_check_member(kind, z.read(n))
            except Exception as e:  # noqa: BLE001 - any failure: not the format written
                raise _pt2_refuse(path, n, str(e) if type(e) is ValueError
                                  else f"{type(e).__name__}: {e}") from None
            if kind in ("weights_config", "constants_config"):
                referenced[n.rsplit("/", 1)[0]] = parsed
        for n, kind in kinds.items():
            folder, base = n.rsplit("/", 1)
            if kind == "raw" and base not in referenced.get(folder, ()):
                raise _pt2_refuse(path, n, "a tensor file that its config does not name")
        for folder, names in referenced.items():
            for base in sorted(names):
                if f"{folder}/{base}" not in kinds:
                    raise _pt2_refuse(path, f"{folder}/{base}", "named by the config but missing")


__all__ = ["UnsafePolicyFile", "check_pt2_archive"]
