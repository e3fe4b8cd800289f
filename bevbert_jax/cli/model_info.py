"""``bevbert-jax model-info``: parameter count (and FLOPs per forward) of a config's model.

Shapes come from ``jax.eval_shape`` (nothing is allocated); FLOPs from XLA's cost analysis of
the lowered forward of one sample per task (no compilation, no execution). Prints ``N params``
on the first line, then a per-module breakdown and what separates a pre-training model
(language side of the cross-modal layers + MLM/MSI heads) from a fine-tuning one.
"""

from __future__ import annotations

from bevbert_jax.cli.common import add_config, positive_int
from bevbert_jax.config import load as config_lib


def add_arguments(p) -> None:
    add_config(p)
    p.add_argument("--no-flops", action="store_true", help="skip the FLOP count (faster)")
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=1,
        help="samples per forward for FLOPs (default 1)",
    )


def lang_side_params(shapes) -> int:
    """Parameters of the cross-modal layers' language side (present only with MLM)."""
    from bevbert_jax.trees import count_params  # lazy: start-up (jax)

    total = 0
    for enc in ("topo", "metric"):
        for name, layer in shapes.get(enc, {}).items():
            if name.startswith("layer_"):
                total += count_params({k: v for k, v in layer.items() if k.startswith("lang_")})
    return total


def forward_flops(model, config, task: str, batch_size: int = 1) -> float | None:
    """XLA cost-analysis FLOPs of one ``task`` forward (eval mode) over ``batch_size`` samples."""
    import jax  # lazy: start-up

    from bevbert_jax.models import bevbert  # lazy: start-up

    shapes = bevbert.param_shapes(model, config)
    example = jax.eval_shape(
        lambda: bevbert.init_batch(config, batch_size, tasks=bevbert._batch_tasks(model.tasks))
    )
    fn = jax.jit(lambda p, b: model.apply({"params": p}, b, task, True))
    cost = fn.lower(shapes, example).cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    return None if not cost else float(cost.get("flops", 0.0))


def run(args) -> int:
    cfg = config_lib.load_config(args.config, args.config_overrides)
    from bevbert_jax.models import bevbert  # lazy: start-up
    from bevbert_jax.trees import count_params  # lazy: start-up (jax)

    model = bevbert.from_config(cfg)
    shapes = bevbert.param_shapes(model, cfg)
    n = count_params(shapes)
    print(f"{n} params ({n / 1e6:.2f}M)")
    print(
        f"config {args.config}: variant={model.map_variant}, tasks={tuple(model.tasks)}, "
        f"dtype={cfg.model.dtype}, hidden={model.hidden}, layers text/pano/topo/metric="
        f"{model.text_layers}/{model.pano_layers}/{model.topo_layers}/{model.metric_layers}, "
        f"vocab={model.vocab_size}"
    )
    for k in sorted(shapes):
        print(f"  {k:12s} {count_params(shapes[k]) / 1e6:9.2f}M")
    lang = lang_side_params(shapes)
    heads = sum(
        count_params(shapes[k]) for k in ("mlm_head", "msi_head", "mrc_head") if k in shapes
    )
    if lang or heads:
        print(
            f"pre-training extras: language side of the cross-modal layers {lang / 1e6:.2f}M"
            f" + MLM/MSI/MRC heads {heads / 1e6:.2f}M = {(lang + heads) / 1e6:.2f}M; the "
            f"fine-tuning model without them has {(n - lang - heads) / 1e6:.2f}M"
        )
    emb = count_params(shapes["text"]["embeddings"])
    print(
        f"text embeddings {emb / 1e6:.2f}M (vocab {model.vocab_size} x {model.hidden} + "
        "positions + types)"
    )
    if not args.no_flops:
        tasks = [t for t in bevbert._init_tasks(model)]
        if model.has_objects and model.has_metric and "og" not in tasks:
            tasks.append("og")
        for t in tasks:
            f = forward_flops(model, cfg, t, args.batch_size)
            if f is not None:
                print(f"forward FLOPs ({t}, batch {args.batch_size}, eval): {f / 1e9:.2f} GFLOP")
    return 0
