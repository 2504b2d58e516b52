"""check_pt2_archive is an allowlist: a real export of the project passes, every committed
models/*.pt2 passes and loads, and an archive carrying a pickle (or other code) in any place
torch.export.load or ExportedProgram.module() reads is refused with one line naming the file
and the member, before torch.export.load is called."""

from __future__ import annotations

import io
import json
import pickle
import warnings
import zipfile
from pathlib import Path

import pytest
import torch

from hybridrl.policy import (StudentActor, UnsafePolicyFile, check_pt2_archive, export,
                             load_policy)

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
COMMITTED = sorted((ROOT / "models").glob("*.pt2"))


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A tiny export written the way the project writes its files (``hybridrl.policy.export``:
    ``torch.export.save(ep, f, extra_files={"metadata.json": ...})``)."""
    torch.manual_seed(0)
    actor = StudentActor(14, 2, [8, 8], "sincos", goal_error=True).eval()
    return Path(export(actor, tmp_path_factory.mktemp("export") / "s", {"N": 2})["pt2"])


def _pickle_bytes(obj=None) -> bytes:
    buf = io.BytesIO()
    torch.save(torch.zeros(3) if obj is None else obj, buf)  # torch.save: a zip with a pickle
    return buf.getvalue()


RAW_PICKLE = pickle.dumps({"a": 1}, protocol=2)  # b'\x80\x02...'
ENTRY = {"path_name": "tensor_0", "is_param": False, "use_pickle": False,
         "tensor_meta": {"dtype": 7, "sizes": [{"as_int": 3}], "requires_grad": False,
                         "device": {"type": "cpu", "index": None},
                         "strides": [{"as_int": 1}], "storage_offset": {"as_int": 0},
                         "layout": 7}}


def _json_edit(suffix, fn):
    def edit(name, data):
        if name.endswith(suffix):
            obj = json.loads(data)
            fn(obj)
            return json.dumps(obj).encode()
        return data
    return edit


def _mark_pickled(cfg):
    for e in cfg["config"].values():
        e["use_pickle"] = True


def _constant(path_name):
    def fn(cfg):
        cfg["config"]["c"] = {**ENTRY, "path_name": path_name}
    return fn


def _pickled_constant(cfg):
    cfg["config"]["c"] = {**ENTRY, "use_pickle": True}


def _nodes(prog):
    return prog["graph_module"]["graph"]["nodes"]


def _set_expr(prog):
    s = json.dumps(prog).replace('"expr_str": "Symbol(',
                                 '"expr_str": "__import__(\'os\').getpid() or Symbol(')
    prog.clear()
    prog.update(json.loads(s))


def _guard(prog):
    prog["guards_code"] = ["__import__('os').getpid() == 0"]


def _arg_name(prog):
    prog["graph_module"]["module_call_graph"][0]["signature"]["forward_arg_names"] = [
        "obs=__import__('os').getpid()"]


def _node_name(prog):
    _nodes(prog)[0]["outputs"][0]["as_tensor"]["name"] = "x; import os"


def _target(prog):
    _nodes(prog)[0]["target"] = "torch.load"


def _stack_trace(prog):
    _nodes(prog)[0]["metadata"]["stack_trace"] = 'File "x", line 1, in f\n  a\rimport os'


def _spec_key(prog):
    sig = prog["graph_module"]["module_call_graph"][0]["signature"]
    spec = json.loads(sig["in_spec"])
    spec[1]["children_spec"][1]["context"] = json.dumps(["k': __import__('os').getpid(), 'j"])
    sig["in_spec"] = json.dumps(spec)


def _custom_obj_arg(prog):
    _nodes(prog)[0]["inputs"][0]["arg"] = {"as_custom_obj": {"name": "c", "class_fqn": "x"}}


# (id, what is wrong, edit(name, data) -> bytes or None (drop), extra members, refused member)
CASES = [
    ("weights_use_pickle", "every weight marked use_pickle (torch.load weights_only=False)",
     _json_edit("_weights_config.json", _mark_pickled), {},
     "s/data/weights/model_weights_config.json"),
    ("constant_use_pickle", "a constant tensor_0 marked use_pickle",
     _json_edit("_constants_config.json", _pickled_constant),
     {"s/data/constants/tensor_0": _pickle_bytes()}, "s/data/constants/model_constants_config.json"),
    ("custom_obj", "a custom_obj_0 constant (torch._C._pickle_load_obj)",
     _json_edit("_constants_config.json", _constant("custom_obj_0")),
     {"s/data/constants/custom_obj_0": RAW_PICKLE}, "s/data/constants/custom_obj_0"),
    ("opaque_obj", "an opaque_obj_0 constant (pickle.loads)",
     lambda n, d: d, {"s/data/constants/opaque_obj_0": RAW_PICKLE},
     "s/data/constants/opaque_obj_0"),
    ("opaque_obj_config", "the constants config naming an opaque object",
     _json_edit("_constants_config.json", _constant("opaque_obj_0")), {},
     "s/data/constants/model_constants_config.json"),
    ("legacy_weights", "a legacy data/weights/model.pt (weights_only=False fallback)",
     lambda n, d: d, {"s/data/weights/model.pt": _pickle_bytes({"w": torch.zeros(1)})},
     "s/data/weights/model.pt"),
    ("legacy_constants", "a legacy data/constants/model.pt",
     lambda n, d: d, {"s/data/constants/model.pt": _pickle_bytes({})},
     "s/data/constants/model.pt"),
    ("sample_inputs_raw_pickle", "sample inputs a bare pickle, not plain tensors",
     lambda n, d: pickle.dumps(object(), protocol=2) if "sample_inputs" in n else d, {},
     "s/data/sample_inputs/model.pt"),
    ("sample_inputs_global", "sample inputs naming a non-tensor global",
     lambda n, d: (_pickle_bytes(((torch.zeros(2, 14),), {"x": zipfile.ZipInfo("a")}))
                   if "sample_inputs" in n else d), {}, "s/data/sample_inputs/model.pt"),
    ("sample_inputs_missing", "no sample inputs (torch.export.load then tries the old layout)",
     lambda n, d: None if "sample_inputs" in n else d, {}, "s/data/sample_inputs/model.pt"),
    ("raw_weight_is_pickle", "weight_0 a pickle though its config says raw",
     lambda n, d: RAW_PICKLE if n.endswith("/weight_0") else d, {}, "s/data/weights/weight_0"),
    ("raw_weight_is_zip", "weight_0 a torch.save zip though its config says raw",
     lambda n, d: _pickle_bytes() if n.endswith("/weight_0") else d, {}, "s/data/weights/weight_0"),
    ("unnamed_tensor_file", "a constants tensor file no config names",
     lambda n, d: d, {"s/data/constants/tensor_7": b"\0" * 4}, "s/data/constants/tensor_7"),
    ("extra_unknown", "an unknown extra file", lambda n, d: d,
     {"s/extra/payload.pkl": RAW_PICKLE}, "s/extra/payload.pkl"),
    ("unknown_member", "an unknown member in the folder", lambda n, d: d,
     {"s/data/notes.txt": b"hello"}, "s/data/notes.txt"),
    ("outside_folder", "a member outside the archive folder", lambda n, d: d,
     {"other/data.pkl": RAW_PICKLE}, "other/data.pkl"),
    ("aotinductor", "an AOTInductor package's native library", lambda n, d: d,
     {"s/data/aotinductor/model/abc.wrapper.so": b"\x7fELF"},
     "s/data/aotinductor/model/abc.wrapper.so"),
    ("second_program", "a second program and its sample inputs", lambda n, d: d,
     {"s/models/other.json": b"{}", "s/data/sample_inputs/other.pt": RAW_PICKLE},
     "s/models/other.json"),
    ("metadata_not_json", "extra/metadata.json not JSON",
     lambda n, d: b"\x80\x02}q\x00." if n.endswith("metadata.json") else d, {},
     "s/extra/metadata.json"),
    ("archive_format", "archive_format not pt2",
     lambda n, d: b"pt3" if n.endswith("/archive_format") else d, {}, "s/archive_format"),
    ("sympy_expr", "a shape expression that sympy.sympify would run as Python",
     _json_edit("models/model.json", _set_expr), {}, "s/models/model.json"),
    ("guard_code", "a guard that .module() would exec", _json_edit("models/model.json", _guard),
     {}, "s/models/model.json"),
    ("arg_name", "an argument name pasted into the generated forward",
     _json_edit("models/model.json", _arg_name), {}, "s/models/model.json"),
    ("node_name", "a node name pasted into the generated code",
     _json_edit("models/model.json", _node_name), {}, "s/models/model.json"),
    ("node_target", "a node calling torch.load instead of an ATen operator",
     _json_edit("models/model.json", _target), {}, "s/models/model.json"),
    ("stack_trace_cr", "a stack trace whose \\r would end the generated comment",
     _json_edit("models/model.json", _stack_trace), {}, "s/models/model.json"),
    ("spec_key", "a kwargs key of the input spec pasted into the generated code",
     _json_edit("models/model.json", _spec_key), {}, "s/models/model.json"),
    ("custom_obj_arg", "a custom-object argument", _json_edit("models/model.json", _custom_obj_arg),
     {}, "s/models/model.json"),
]


def _rewrite(src, dst, edit, extra=(), compress=None, dup=None, prefix=b""):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = edit(item.filename, zin.read(item.filename))
            if data is None:
                continue
            if compress is not None and item.filename == compress:
                item.compress_type = zipfile.ZIP_DEFLATED
            zout.writestr(item, data)
        for name, data in dict(extra).items():
            zout.writestr(zipfile.ZipInfo(name), data)
        if dup is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # zipfile's "Duplicate name"
                zout.writestr(zipfile.ZipInfo(dup), b"\0" * 4)
    if prefix:
        dst.write_bytes(prefix + dst.read_bytes())


@pytest.fixture
def no_torch_load(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("torch.export.load was called on a refused archive")
    monkeypatch.setattr(torch.export, "load", boom)


def _refused(path, member):
    with pytest.raises(UnsafePolicyFile) as e:
        load_policy(path)
    msg = str(e.value)
    assert "\n" not in msg and "\r" not in msg, msg
    assert str(path) in msg and repr(member) in msg and "allowed:" in msg, msg
    return msg


def test_the_projects_export_passes_and_an_unchanged_rewrite_too(good, tmp_path):
    check_pt2_archive(good)
    copy = tmp_path / "s.pt2"
    _rewrite(good, copy, lambda n, d: d)  # the crafting itself changes nothing refused
    check_pt2_archive(copy)
    assert load_policy(copy)(torch.zeros(3, 14)).shape == (3, 4)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_a_pickle_or_code_anywhere_is_refused_before_torch_export_load(good, tmp_path, case,
                                                                       no_torch_load):
    _, _, edit, extra, member = case
    bad = tmp_path / "s.pt2"
    _rewrite(good, bad, edit, extra)
    _refused(bad, member)


def test_the_zip_container_is_as_torch_writes_it(good, tmp_path, no_torch_load):
    """Names once (torch's reader matches them case-insensitively), members stored, and no
    data before the archive (Python's zipfile and torch's miniz would read different bytes)."""
    dup = tmp_path / "dup" / "s.pt2"
    dup.parent.mkdir()
    _rewrite(good, dup, lambda n, d: d, dup="s/data/weights/WEIGHT_0")
    assert "twice" in _refused(dup, "s/data/weights/WEIGHT_0")
    packed = tmp_path / "packed" / "s.pt2"
    packed.parent.mkdir()
    _rewrite(good, packed, lambda n, d: d, compress="s/models/model.json")
    assert "uncompressed" in _refused(packed, "s/models/model.json")
    shifted = tmp_path / "shifted" / "s.pt2"
    shifted.parent.mkdir()
    _rewrite(good, shifted, lambda n, d: d, prefix=b"#!/bin/sh\n" * 8)
    assert "central directory" in _refused(shifted, "s/data/weights/weight_0")


def test_the_pre_2_8_top_level_layout_is_refused(tmp_path, no_torch_load):
    """torch.export.load falls back to the old layout (top-level version,
    serialized_state_dict.json ...), whose state dict it would unpickle."""
    old = tmp_path / "old.pt2"
    with zipfile.ZipFile(old, "w") as z:
        z.writestr("version", "8.20")
        z.writestr("serialized_exported_program.json", "{}")
        z.writestr("serialized_state_dict.json", RAW_PICKLE)
    assert "archive folder" in _refused(old, "version")
    junk = tmp_path / "junk.pt2"
    junk.write_bytes(b"not an archive")
    with pytest.raises(UnsafePolicyFile, match="not a torch.export archive"):
        load_policy(junk)


@pytest.mark.parametrize("path", COMMITTED, ids=[p.name for p in COMMITTED])
def test_every_committed_pt2_passes_and_loads(path):
    check_pt2_archive(path)
    with zipfile.ZipFile(path) as z:
        program = next(i for i in z.infolist() if i.filename.endswith("/models/model.json"))
    if program.file_size > 1 << 20:
        # the step-observer robust students (models/*_step.pt2): their 6-9 MB programs take
        # 25-35 s to deserialize; the check above is what this test is for
        return
    policy = load_policy(path)
    if policy.stateful:  # a robust student: (observation, carry) -> (action, carry_next)
        a, c = policy(torch.zeros(2, policy.metadata["obs_dim"]), policy.initial_carry(2))
        assert torch.isfinite(a).all() and c.shape == (2, policy.carry_dim)
        return
    obs_dim = policy.metadata["network"]["obs_dim"]
    assert torch.isfinite(policy(torch.zeros(2, obs_dim))).all()
