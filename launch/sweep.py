#!/usr/bin/env python
"""Expands a config file's ``sweep(add)`` into one command and one workdir per run.

    python launch/sweep.py --config configs/synthetic.py --command pretrain --workdir runs/abl
    python launch/sweep.py ... --run          # run them one after another

Each ``add(**overrides)`` call in ``sweep`` becomes
``bevbert-jax COMMAND --config FILE --workdir WORKDIR/NAME --config.k=v ...`` where NAME is
made from the overrides. Extra ``--config.k=v`` arguments given here apply to every run.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path


def expand(config: str, command: str, workdir: str, extra: list[str]) -> list[list[str]]:
    """Returns one argv per run of the config file's sweep."""
    from bevbert_jax import config_lib

    module, arg = config_lib.load_module(config)
    if not hasattr(module, "sweep"):
        raise config_lib.ConfigError(f"{config} has no sweep(add) function")
    runs: list[dict] = []
    module.sweep(lambda **kw: runs.append(kw))
    base = config_lib.load_config(config, extra)  # fails early on bad extra overrides
    cmds = []
    seen = set()
    for kw in runs:
        for k, v in kw.items():  # every key must exist and parse
            config_lib.apply_override(base.copy_and_resolve_references(), k, _text(v))
        name = "_".join(f"{k.split('.')[-1]}={_text(v)}" for k, v in kw.items()) or "base"
        name = re.sub(r"[^A-Za-z0-9_.=,-]+", "", name.replace(" ", ""))
        while name in seen:
            name += "_"
        seen.add(name)
        cmd = ["bevbert-jax", command, "--config", config, "--workdir", f"{workdir}/{name}"]
        cmd += [f"--config.{k}={_text(v)}" for k, v in kw.items()] + [f"--{e}" for e in extra]
        cmds.append(cmd)
    return cmds


def _text(v) -> str:
    if isinstance(v, (tuple, list)):
        return json.dumps(list(v)).replace(" ", "")
    return str(v)


def main(argv=None) -> int:
    from bevbert_jax import config_lib

    rest, extra = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True)
    p.add_argument("--command", default="pretrain")
    p.add_argument("--workdir", required=True)
    p.add_argument("--run", action="store_true", help="run the commands sequentially")
    a = p.parse_args(rest)
    try:
        cmds = expand(a.config, a.command, a.workdir, extra)
    except config_lib.ConfigError as e:
        print(f"sweep: error: {e}", file=sys.stderr)
        return 2
    for cmd in cmds:
        print(shlex.join(cmd))
    if a.run:
        Path(a.workdir).mkdir(parents=True, exist_ok=True)
        for i, cmd in enumerate(cmds):
            print(f"[{i + 1}/{len(cmds)}] {shlex.join(cmd)}", flush=True)
            rc = subprocess.call(cmd)
            if rc:
                print(f"sweep: run {i + 1} failed with exit {rc}; stopping", file=sys.stderr)
                return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
