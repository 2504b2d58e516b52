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
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from hybridrl.cli import run_main
from hybridrl.cli.args import creatable, existing_file, key, parse
from hybridrl.config import ConfigError, refuse_bad_input

PROG = "export.py"


def _onnx(v) -> str | None:
    if v is None:
        return None
    if not Path(v).is_file():
        return "no such file"
    return None if str(v).endswith(".onnx") else ("re-export reads an .onnx export (its named "
                                                  "weights and metadata)")


@dataclass
class ExportKeys:
    checkpoint: Optional[str] = key(check=existing_file, null="none: give policy=",
                                    default=None)
    policy: Optional[str] = key(check=_onnx, null="none: give checkpoint=", default=None)
    out: Optional[str] = key(check=creatable, null="required: the path stem",
                             default=None)
    config: Optional[str] = key(check=existing_file,
                                null="config.yaml two levels above the checkpoint",
                                default=None)
    int8: bool = key(default=False)
    overwrite: bool = key(default=False)


def _check(cfg: dict) -> None:
    if cfg["out"] is None or (cfg["checkpoint"] is None) == (cfg["policy"] is None):
        raise ConfigError("give out= and exactly one of checkpoint= or policy=")
    if cfg["config"] is not None and cfg["checkpoint"] is None:
        raise ConfigError("config= goes with checkpoint= (a re-export carries its metadata)")
    # the files export() writes: an existing one (a committed model) only with overwrite=true
    suffixes = (".pt2", ".onnx", ".json") + (("_int8.onnx",) if cfg["int8"] else ())
    there = [f"{cfg['out']}{x}" for x in suffixes if Path(f"{cfg['out']}{x}").exists()]
    if there and not cfg["overwrite"]:
        raise ConfigError(f"out={cfg['out']}: would overwrite {', '.join(there)}; give "
                          "overwrite=true to replace them")


def main(argv=None):
    """Bad input (a key, a value, a file) raises ``BadInput`` before any work (exit 2)."""
    args = parse(PROG, ExportKeys, argv, __doc__, _check)
    if args is None:  # --help
        return None
    import torch

    from hybridrl.policy import actor_from_onnx, export, load_checkpoint, load_policy

    int8 = args["int8"]
    if args["checkpoint"] is not None:
        from omegaconf import OmegaConf

        from hybridrl.algos.common import Context, export_metadata
        from hybridrl.plant.params import presets

        ck = Path(args["checkpoint"])
        cfg_path = Path(args["config"] or ck.resolve().parent.parent / "config.yaml")
        if not cfg_path.exists():
            with refuse_bad_input(PROG):
                raise ConfigError(f"checkpoint={ck}: no config at {cfg_path}; give config=PATH")
        cfg = OmegaConf.to_container(OmegaConf.load(cfg_path), resolve=True)
        actor, saved = load_checkpoint(ck)
        ctx = Context(run_dir=ck.parent, params=presets(int(cfg["arm"]["n"])),
                      env_kwargs={k: bool(cfg["env"][k]) for k in ("obs_pressure", "obs_sincos")})
        meta = export_metadata(ctx, cfg, {"checkpoint": str(ck)})
        if meta["obs_dim"] != actor.obs_dim:
            with refuse_bad_input(PROG):
                raise ConfigError(f"checkpoint={ck} takes observations of width "
                                  f"{actor.obs_dim}, the config's env gives {meta['obs_dim']}")
        source = None
    else:
        source = Path(args["policy"])
        with refuse_bad_input(PROG):
            try:
                actor, meta = actor_from_onnx(source)
            except (ValueError, KeyError) as e:
                raise ConfigError(f"policy={source}: {e}") from None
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
    run_main(main)
