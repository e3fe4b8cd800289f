"""``bevbert-jax import-checkpoint``: a PyTorch checkpoint of the authors (or LXMERT, XLM-R)
-> an export folder that ``finetune --config.ckpt.init`` and ``evaluate --export`` take.

::

    bevbert-jax import-checkpoint --config configs/r2r_finetune.py \\
        --torch-checkpoint ckpts/r2r_best --export exports/r2r_best [--source auto] \\
        [--checkpoint-fusion-rule reference] [--overwrite]

``--torch-checkpoint`` is a ``.pth`` / ``.pt`` file (the authors' suffix-less ``r2r_best``
too; reading it needs the ``.[torch]`` extra) or a ``.npz`` of the same names. The config says
what the parameters are for (layer counts, sizes, tasks); what the checkpoint lacks (LXMERT has
no panorama or map encoders, a pre-training checkpoint no fine-tuning head) comes from the
config's fresh init, and the report says which. See :mod:`bevbert_jax.convert`.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import add_config, add_no_progress
from bevbert_jax.config import load as config_lib

SOURCES = ("auto", "lxmert", "bevbert", "xlmr")


def add_arguments(p) -> None:
    add_config(p)
    p.add_argument("--torch-checkpoint", required=True, help="the .pth/.pt (or .npz) file")
    p.add_argument("--export", required=True, help="the export folder to write")
    p.add_argument("--source", choices=SOURCES, default="auto", help="the checkpoint's kind")
    p.add_argument(
        "--checkpoint-fusion-rule",
        choices=("paper", "reference"),
        default=None,
        help="the HSAP fusion rule the checkpoint was trained with (default: the source's)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an earlier export there")
    add_no_progress(p)  # accepted as every long command does; the import draws no bar


def run(args) -> int:
    import jax  # lazy: start-up

    from bevbert_jax import convert  # lazy: start-up
    from bevbert_jax import export as export_lib  # lazy: start-up
    from bevbert_jax.models import bevbert  # lazy: start-up
    from bevbert_jax.train.state import load_state_dict  # lazy: start-up

    cfg = config_lib.load_config(args.config, args.config_overrides)
    export_lib.check_export_out(Path(args.export).absolute(), args.overwrite)  # before any work
    sd = load_state_dict(args.torch_checkpoint, what="--torch-checkpoint")
    model = bevbert.from_config(cfg)

    def convert_with(fresh):
        return convert.from_torch(
            sd,
            cfg,
            source=args.source,
            init_params=fresh,
            tasks=tuple(model.tasks),
            strict=fresh is not None,
            checkpoint_fusion_rule=args.checkpoint_fusion_rule,
            what=str(args.torch_checkpoint),
        )

    params, report = convert_with(None)
    if report.missing or report.mismatched:  # the fresh init fills the rest (and names a misfit)
        init = jax.jit(lambda rng: bevbert.init_params(model, cfg, rng))
        params, report = convert_with(jax.device_get(init(jax.random.key(int(cfg.seed)))))
    out = export_lib.export({"params": params}, args.export, cfg, step=0, overwrite=args.overwrite)
    print(
        f"{report.source}: {len(report.loaded)} parameters from {args.torch_checkpoint}, "
        f"{len(report.missing)} from the fresh init, {len(report.unused)} checkpoint keys unused"
    )
    for what, names in (("fresh init", report.missing), ("unused", report.unused)):
        if names:
            more = f" (+{len(names) - 5} more)" if len(names) > 5 else ""
            print(f"  {what}: {', '.join(names[:5])}{more}")
    print(f"wrote the export {out}")
    return 0
