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


def _load(config: str, overrides: list[str], command: str, workdir: Path) -> None:
    """Loads and validates a run's config as its command will: for ``demo`` both of its stages
    (so ``pretrain.KEY`` / ``finetune.KEY`` overrides, which reach one stage, are understood)."""
    from bevbert_jax.config import load as config_lib

    if command == "demo":
        from bevbert_jax import demo

        demo.configs(config, overrides, workdir)
    else:
        config_lib.load_config(config, overrides)


def _extra_keys(extra: list[str], command: str) -> set[str]:
    """The config keys the extra overrides set, as a sweep's runs name them (for ``demo``, what
    reaches either stage: ``finetune.model.kappa`` sets ``model.kappa``)."""
    if command == "demo":
        from bevbert_jax import demo

        extra = [*demo.stage_overrides(extra, "pretrain"), *demo.stage_overrides(extra, "finetune")]
    return {e.partition("=")[0].removeprefix("config.") for e in extra}


def expand(config: str, command: str, workdir: str, extra: list[str]) -> list[list[str]]:
    """Returns one argv per run of the config file's sweep.

    Every run's full config (the file, the run's overrides, then ``extra``) is loaded and
    validated here, before anything runs (for ``demo``, both of its stages, as the demo loads
    them); a ConfigError names each run that fails.
    """
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import ConfigError

    module, _ = config_lib.load_module(config)
    if not hasattr(module, "sweep"):
        raise ConfigError(f"{config} has no sweep(add) function")
    runs: list[dict] = []
    module.sweep(lambda **kw: runs.append(kw))
    # a bad extra override is one error, not one per run
    _load(config, list(extra), command, Path(workdir) / "_check")
    extra_keys = _extra_keys(list(extra), command)
    cmds, failed = [], []
    seen = set()
    for i, kw in enumerate(runs):
        name = run_name(kw)
        while name in seen:
            name += "_"
        seen.add(name)
        overrides = [f"{k}={_text(v)}" for k, v in kw.items()]
        try:
            clash = sorted(set(kw) & extra_keys)
            if clash:
                raise ConfigError(
                    f"the extra overrides set {', '.join(clash)}, which "
                    "this run sweeps; drop them or the run"
                )
            _load(config, overrides + list(extra), command, Path(workdir) / name)
        except ConfigError as e:
            failed.append(
                f"run {i + 1}/{len(runs)} {name} ({' '.join(overrides)}): "
                + str(e).replace("\n", "\n    ")
            )
            continue
        cmd = ["bevbert-jax", command, "--config", config, "--workdir", f"{workdir}/{name}"]
        cmd += [f"--config.{o}" for o in overrides] + [f"--{e}" for e in extra]
        cmds.append(cmd)
    if failed:
        raise ConfigError(
            f"{len(failed)} of {len(runs)} runs of the sweep of {config} "
            "have invalid configs (nothing was run):\n  " + "\n  ".join(failed)
        )
    return cmds


def run_name(kw: dict) -> str:
    """Workdir name of one run, made from its overrides."""
    name = "_".join(f"{k.split('.')[-1]}={_text(v)}" for k, v in kw.items()) or "base"
    return re.sub(r"[^A-Za-z0-9_.=,-]+", "", name.replace(" ", ""))


def _text(v) -> str:
    if isinstance(v, (tuple, list)):
        return json.dumps(list(v)).replace(" ", "")
    return str(v)


def main(argv=None) -> int:
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import ConfigError

    rest, extra = config_lib.split_config_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True)
    p.add_argument("--command", default="pretrain")
    p.add_argument("--workdir", required=True)
    p.add_argument("--run", action="store_true", help="run the commands sequentially")
    a = p.parse_args(rest)
    try:
        cmds = expand(a.config, a.command, a.workdir, extra)
    except ConfigError as e:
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
