"""Export a student checkpoint as TorchScript + ONNX + JSON metadata.

    python scripts/export.py checkpoint=runs/x/checkpoints/round_2.pt out=models/n2_student
    python scripts/export.py checkpoint=... out=... config=runs/x/config.yaml

Keys (``key=value``): ``checkpoint`` (a ``hybridrl.policy.save_checkpoint`` file), ``out`` (the
path stem: writes ``<out>.pt``, ``<out>.onnx``, ``<out>.json``), ``config`` (the run's resolved
config; default: ``config.yaml`` two levels above the checkpoint, i.e. the run directory's).
The metadata (N, observation layout and options, encoding, action map, limits, config hash) is
embedded in both files.  Prints one JSON object last.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from omegaconf import OmegaConf


def main(argv):
    args = dict(a.split("=", 1) for a in argv)
    unknown = set(args) - {"checkpoint", "out", "config"}
    if unknown or "checkpoint" not in args or "out" not in args:
        print(f"usage: export.py checkpoint=PATH out=STEM [config=PATH] (unknown: {sorted(unknown)})",
              file=sys.stderr)
        sys.exit(2)
    from hybridrl.algos.common import Context, export_metadata
    from hybridrl.plant.params import presets
    from hybridrl.policy import export, load_checkpoint, load_policy

    ck = Path(args["checkpoint"])
    cfg_path = Path(args.get("config") or ck.resolve().parent.parent / "config.yaml")
    if not cfg_path.exists():
        print(f"no config at {cfg_path}; give config=PATH", file=sys.stderr)
        sys.exit(2)
    cfg = OmegaConf.to_container(OmegaConf.load(cfg_path), resolve=True)
    actor, saved = load_checkpoint(ck)
    ctx = Context(run_dir=ck.parent, params=presets(int(cfg["arm"]["n"])),
                  env_kwargs={k: bool(cfg["env"][k]) for k in ("obs_pressure", "obs_sincos")})
    meta = export_metadata(ctx, cfg, {"checkpoint": str(ck)})
    if meta["obs_dim"] != actor.obs_dim:
        print(f"checkpoint takes observations of width {actor.obs_dim}, the config's env gives "
              f"{meta['obs_dim']}", file=sys.stderr)
        sys.exit(2)
    paths = export(actor, args["out"], meta)
    sizes = {k: Path(v).stat().st_size for k, v in paths.items()}
    loaded = {k: load_policy(paths[k]).kind for k in ("pt", "onnx")}
    print(json.dumps({"export": paths, "bytes": sizes, "loaded": loaded,
                      "config_hash": meta["config_hash"]}))


if __name__ == "__main__":
    main(sys.argv[1:])
