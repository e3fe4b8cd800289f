"""Does a pre-trained model read the instruction? HSAP accuracy with and without the right text.

For every HSAP sample of a split (the maps of expert-path prefixes), the export's fused action
prediction is scored twice: with the sample's own instruction, and with the instruction of the
sample half the split away (another path; :func:`bevbert_jax.pretrain.input.text_partners`, the
pairing of pre-training's ``eval/<split>/hsap/shuffled_text_fused_acc``). A model that ignores
the instruction scores the same both ways. The table splits the samples by decision:

- ``first step``: t = 0, where the instruction's first clause ("turn left ...") decides;
- ``later steps``: t > 0;
- ``stop``: the expert stops here (the instruction says where the path ends);
- ``later moves``: t > 0 and the expert moves on.

Usage::

    python benchmarks/grounding.py --export W/best [--split val_unseen] [--data-root DIR]
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--export", required=True, help="a pre-training export (W/best)")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--data-root", help="data.root (default: the export's)")
    ap.add_argument("--batch-size", type=int, default=64)
    args = ap.parse_args(argv)

    from bevbert_jax import export as export_lib
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import ConfigError, DataError
    from bevbert_jax.maps.dataset import open_maps
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain import input as input_lib
    from bevbert_jax.pretrain.tasks import ExampleBuilder, collate, eligible_indices
    from bevbert_jax.world import layout

    try:
        params, cfg, _ = export_lib.load_export(args.export)
        if args.data_root:
            cfg = config_lib.from_json_dict(config_lib.to_json_dict(cfg))
            config_lib.apply_override(cfg, "data.root", args.data_root)
        ds = open_maps(layout.data_paths(cfg)["maps"] / args.split)
    except (DataError, ConfigError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    model = bevbert.from_config(cfg, tasks=("hsap",))
    builder = ExampleBuilder(cfg)
    idx = eligible_indices(ds, "hsap")
    partner = input_lib.text_partners(idx)
    t_of = np.array([int(ds.meta(int(i))["t"]) for i in idx])

    @jax.jit
    def predict(p, batch):
        return jnp.argmax(model.apply({"params": p}, batch, "hsap", True)["fused_logits"], -1)

    own, other, target = [], [], []
    bs = int(args.batch_size)
    for s in range(0, len(idx), bs):
        rows = idx[s : s + bs]
        batch = collate([builder.example(ds, int(i), "hsap", int(cfg.seed)) for i in rows])
        n = len(rows)
        if n < bs:  # one compile: pad the last batch with its first row
            batch = {k: np.concatenate([v, np.repeat(v[:1], bs - n, 0)]) for k, v in batch.items()}
        own.append(np.asarray(predict(params, batch))[:n])
        texts = [ds.instruction(partner[int(i)]) for i in rows]
        swapped = dict(batch)
        for j, k in enumerate(("txt_ids", "txt_mask")):
            col = np.stack([x[j] for x in texts]).astype(batch[k].dtype)
            swapped[k] = np.concatenate([col, np.repeat(col[:1], bs - n, 0)]) if n < bs else col
        other.append(np.asarray(predict(params, swapped))[:n])
        target.append(batch["hsap_target"][:n])
    own, other, target = map(np.concatenate, (own, other, target))
    ok = target >= 0
    groups = (
        ("all", ok),
        ("first step", ok & (t_of == 0)),
        ("later steps", ok & (t_of > 0)),
        ("stop", ok & (target == 0)),
        ("later moves", ok & (t_of > 0) & (target != 0)),
    )
    print(f"HSAP fused accuracy, {args.split}, {args.export}")
    print("| decisions | n | own instruction | another path's | gap |")
    print("|---|---:|---:|---:|---:|")
    for name, sel in groups:
        if not sel.any():
            continue
        a, b = np.mean(own[sel] == target[sel]), np.mean(other[sel] == target[sel])
        print(f"| {name} | {int(sel.sum())} | {a:.3f} | {b:.3f} | {a - b:+.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
