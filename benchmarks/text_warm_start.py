"""A language warm start, measured: MLM on the instructions alone, written as an export.

The paper's text encoder starts from LXMERT; the demo's starts from nothing. This script trains
the model's text encoder and MLM head on the training split's instructions only (BERT masking
as pre-training's MLM, no map, no cross-modal layers) and writes a params-only export of the
whole model (every other parameter as initialised from ``--seed``), which pre-training takes as
its start::

    python benchmarks/text_warm_start.py --data-root W/world --out W/text_warm --steps 400
    bevbert-jax pretrain --config configs/synthetic.py --config.data.root=W/world \\
        --workdir W/pretrain_warm --config.ckpt.init=W/text_warm

It prints the masked-token accuracy as it goes and the wall time; docs/results.md has what the
warm start did to the pre-trained model's use of the instruction (benchmarks/grounding.py).
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", required=True, help="the world (its maps built)")
    ap.add_argument("--out", required=True, help="the export folder to write (new or empty)")
    ap.add_argument("--config", default="synthetic", help="the pre-training config")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--max-predictions", type=int, help="masked slots a row (default: the config's)"
    )
    ap.add_argument(
        "--corpus-vocab",
        action="store_true",
        help="score only the word pieces of the training instructions, not all 30522, and draw "
        "the random replacements among them: the MLM head's cost falls with the count",
    )
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from bevbert_jax import export as export_lib
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.errors import ConfigError, DataError
    from bevbert_jax.maps.dataset import open_maps
    from bevbert_jax.models import bevbert
    from bevbert_jax.pretrain.tasks import ExampleBuilder, mask_tokens
    from bevbert_jax.world import layout

    try:
        cfg = config_lib.load_config(args.config, {"data.root": args.data_root, "seed": args.seed})
        out = Path(args.out).absolute()
        if out.exists() and any(out.iterdir()):
            raise DataError(f"{out} is not empty; choose another --out (nothing was written)")
        ds = open_maps(layout.data_paths(cfg)["maps"] / "train")
    except (DataError, ConfigError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    model = bevbert.from_config(cfg)
    params = jax.jit(lambda k: bevbert.init_params(model, cfg, k))(jax.random.key(args.seed))
    text, text_len = np.asarray(ds.text), np.asarray(ds.text_len)
    L = text.shape[1]
    builder = ExampleBuilder(cfg)
    tok = builder.tokenizer
    special = (int(tok.cls_id), int(tok.sep_id), int(tok.pad_id))
    sched = optax.warmup_cosine_decay_schedule(
        0.0, args.lr, max(args.steps // 20, 1), args.steps, args.lr / 100
    )
    tx = optax.adamw(sched, weight_decay=0.01)
    P = args.max_predictions or builder.sizes["P"]
    opt = tx.init(params)

    V = int(cfg.model.vocab_size)
    corpus = np.unique(np.concatenate([text[i, : text_len[i]] for i in range(len(text))]))
    words = np.setdiff1d(corpus, special)  # the corpus's random replacements
    if args.corpus_vocab:
        vocab = jnp.asarray(corpus)
        column = np.zeros(V, np.int32)  # a label's column among the corpus's tokens
        column[corpus] = np.arange(len(corpus))
        word_range = (V, V + len(words))  # drawn past the vocabulary, mapped onto words below
    else:
        vocab, column, word_range = None, np.arange(V, dtype=np.int32), builder.word_range

    def text_mlm(m, ids, mask, pos):  # the text encoder and the MLM head, nothing else
        h = jnp.take_along_axis(m.encode_text(ids, mask, True), pos[..., None], axis=1)
        if vocab is None:
            return m.mlm_head(h, m.text.embeddings.attend)
        rows = m.text.embeddings.word_embeddings.embedding[vocab]  # [K, D]
        return m.mlm_head(h, lambda x: x @ rows.T.astype(x.dtype), vocab_ids=vocab)

    def loss_fn(p, ids, mask, pos, labels, w):
        logits = model.apply({"params": p}, ids, mask, pos, method=text_mlm).astype(jnp.float32)
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
        n = jnp.maximum(w.sum(), 1.0)
        return (ce * w).sum() / n, ((jnp.argmax(logits, -1) == labels) * w).sum() / n

    @jax.jit
    def step(p, o, *batch):
        (loss, acc), g = jax.value_and_grad(loss_fn, has_aux=True)(p, *batch)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, loss, acc

    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    for s in range(args.steps):
        rows = rng.integers(0, len(text), args.batch_size)
        masks = np.arange(L)[None] < text_len[rows][:, None]
        cols = [
            mask_tokens(
                text[r],
                masks[j],
                rng,
                prob=float(cfg.tasks.mlm_mask_prob),
                mask_id=int(tok.mask_id),
                word_range=word_range,
                special_ids=special,
                max_predictions=P,
            )
            for j, r in enumerate(rows)
        ]
        ids, pos, labels, w = (np.stack(c) for c in zip(*cols))
        if args.corpus_vocab:  # random replacements come from the corpus too
            ids = np.where(ids >= V, words[np.clip(ids - V, 0, len(words) - 1)], ids)
        labels = column[labels]
        params, opt, loss, acc = step(params, opt, ids, masks, pos, labels, w)
        if s % 100 == 0 or s == args.steps - 1:
            print(
                f"step {s}: loss {float(loss):.3f}, masked-token acc {float(acc):.3f}, "
                f"{time.time() - t0:.0f} s",
                flush=True,
            )
    out = export_lib.export(types.SimpleNamespace(params=params), out, cfg, step=args.steps)
    print(f"{args.steps} steps in {time.time() - t0:.0f} s; export -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
