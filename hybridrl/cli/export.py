"""Export a student as a torch.export program (.pt2) + ONNX + JSON metadata.

    python scripts/export.py checkpoint=runs/x/checkpoints/round_2.pt out=models/n2_student
    python scripts/export.py checkpoint=... out=... config=runs/x/config.yaml
    python scripts/export.py policy=models/n2_student.onnx out=models/n2_student overwrite=true

Keys (``key=value``): ``checkpoint`` (a ``hybridrl.policy.save_checkpoint`` file) or ``policy``
(an existing ONNX export of this project, whose weights and metadata are carried over: for
re-exporting a file whose checkpoint is gone, e.g. onto a newer export format), ``out`` (the
path stem: writes ``<out>.pt2``, ``<out>.onnx``, ``<out>.json``), ``config`` (with
``checkpoint``: the run's resolved config; default: ``config.yaml`` two levels above the
checkpoint, i.e. the run directory's), ``int8`` (``true``: also ``<out>_int8.onnx``, ONNX
Runtime's dynamic int8 weights; default false), ``overwrite`` (``true``: replace existing
files at ``out``; default false: refused, so a committed model is not overwritten by accident).  The metadata (N, observation layout and
options, encoding, action map, limits, config hash) is embedded in both files.  Prints one JSON
object last; the re-export is checked to act as the source file does (max action difference on
4,096 random observations in the JSON).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

KEYS = ("checkpoint", "policy", "out", "config", "int8", "overwrite")
USAGE = ("usage: export.py (checkpoint=PATH [config=PATH] | policy=FILE.onnx) out=STEM "
         "[int8=true] [overwrite=true]")


def _refuse(msg: str):
    print(f"export.py: {msg}", file=sys.stderr)
    sys.exit(2)


def _parse(argv) -> dict:
    from hybridrl.config import ConfigError, key_values

    try:
        args = key_values(argv, KEYS, USAGE)
    except ConfigError as err:
        _refuse(str(err))
    if "out" not in args or ("checkpoint" in args) == ("policy" in args):
        _refuse(f"give out= and exactly one of checkpoint= or policy=; {USAGE}")
    for k in ("int8", "overwrite"):
        if args.get(k, "false").lower() not in ("true", "false"):
            _refuse(f"{k}={args[k]!r}; allowed: true, false")
    # the files export() writes: an existing one (a committed model) only with overwrite=true
    suffixes = (".pt2", ".onnx", ".json") + (("_int8.onnx",)
                                             if args.get("int8", "false").lower() == "true" else ())
    there = [f"{args['out']}{x}" for x in suffixes if Path(f"{args['out']}{x}").exists()]
    if there and args.get("overwrite", "false").lower() != "true":
        _refuse(f"out={args['out']}: would overwrite {', '.join(there)}; give overwrite=true "
                "to replace them")
    src = Path(args.get("checkpoint") or args["policy"])
    if not src.is_file():
        _refuse(f"{'checkpoint' if 'checkpoint' in args else 'policy'}={src}: no such file")
    if "policy" in args and src.suffix != ".onnx":
        _refuse(f"policy={src}: re-export reads an .onnx export (its named weights and metadata)")
    return args


def main(argv):
    args = _parse(argv)
    import torch

    from hybridrl.policy import actor_from_onnx, export, load_checkpoint, load_policy

    int8 = args.get("int8", "false").lower() == "true"
    if "checkpoint" in args:
        from omegaconf import OmegaConf

        from hybridrl.algos.common import Context, export_metadata
        from hybridrl.plant.params import presets

        ck = Path(args["checkpoint"])
        cfg_path = Path(args.get("config") or ck.resolve().parent.parent / "config.yaml")
        if not cfg_path.exists():
            _refuse(f"no config at {cfg_path}; give config=PATH")
        cfg = OmegaConf.to_container(OmegaConf.load(cfg_path), resolve=True)
        actor, saved = load_checkpoint(ck)
        ctx = Context(run_dir=ck.parent, params=presets(int(cfg["arm"]["n"])),
                      env_kwargs={k: bool(cfg["env"][k]) for k in ("obs_pressure", "obs_sincos")})
        meta = export_metadata(ctx, cfg, {"checkpoint": str(ck)})
        if meta["obs_dim"] != actor.obs_dim:
            _refuse(f"checkpoint takes observations of width {actor.obs_dim}, the config's env "
                    f"gives {meta['obs_dim']}")
        source = None
    else:
        source = Path(args["policy"])
        try:
            actor, meta = actor_from_onnx(source)
        except (ValueError, KeyError) as e:
            _refuse(f"policy={source}: {e}")
        meta = {k: v for k, v in meta.items() if k != "network"}
        meta["reexported_from"] = source.name
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(4096, actor.obs_dim, generator=g) * 2
    # the source file's own actions, read with its runtime before an in-place re-export
    src_actions = None if source is None else load_policy(source)(obs)
    paths = export(actor, args["out"], meta, int8=int8)
    sizes = {k: Path(v).stat().st_size for k, v in paths.items()}
    loaded = {k: load_policy(paths[k]).kind for k in ("pt2", "onnx")}
    out = {"export": paths, "bytes": sizes, "loaded": loaded,
           "config_hash": meta.get("config_hash")}
    with torch.no_grad():
        ref = actor(obs)
    out["max_action_diff_vs_module"] = {k: float((load_policy(paths[k])(obs) - ref).abs().max())
                                        for k in ("pt2", "onnx")}
    if src_actions is not None:
        out["max_action_diff_vs_source"] = float((src_actions - load_policy(paths["onnx"])(obs))
                                                 .abs().max())
    print(json.dumps(out))


def entry() -> None:
    """``hybridrl-export`` (``python scripts/export.py``): bad input in one line, exit 2."""
    main(sys.argv[1:])
