"""``bevbert-jax check-data``: every input a config's stages need, found or missing.

::

    bevbert-jax check-data --config configs/r2r_finetune.py --config.data.root=D [--no-test]

One line per input (connectivity, each split's annotations, the augmentation, the observation
store or the authors' feature files, REVERIE's objects and boxes): found, missing, optional or
made (by a command, when absent), the file, what it holds (scans, instructions, viewpoints,
shapes and dtypes) and, for a missing one, what makes it. Exits 1 when a required input is
missing or unusable (a feature file lacking viewpoints the annotations walk, a wrong feature
width, scans without connectivity), else 0.
"""

from __future__ import annotations

from bevbert_jax.cli.common import add_config
from bevbert_jax.config import load as config_lib


def add_arguments(p) -> None:
    add_config(p)
    p.add_argument("--no-test", action="store_true", help="leave the test split's annotations out")


def run(args) -> int:
    from bevbert_jax.world import survey  # lazy: start-up

    cfg = config_lib.load_config(args.config, args.config_overrides)
    print(f"inputs of {args.config} (data.root={cfg.data.root}, stage={cfg.get('stage', '')})")
    rows = survey.survey(cfg, with_test=not args.no_test)
    print(survey.format_table(rows))
    bad = [r for r in rows if r.bad]
    if bad:
        print(f"{len(bad)} required input(s) missing or unusable: {', '.join(r.what for r in bad)}")
        return 1
    print("every required input is there")
    return 0
