"""``bevbert-jax export-checkpoint``: an export folder -> a state dict with the authors' names.

::

    bevbert-jax export-checkpoint --export E --out model.npz [--layout pretrain]

``--layout`` ``pretrain`` (``bert.*`` and the heads, as their pre-training model),
``finetune`` (``vln_bert.*``, wrapped as their agent saves it: ``{'vln_bert': {'state_dict':
...}}``) or ``canonical``; default: the export's stage. ``--out`` ending ``.npz`` needs
nothing else; ``.pt`` / ``.pth`` needs the ``.[torch]`` extra.
"""

from __future__ import annotations

from pathlib import Path

from bevbert_jax.cli.common import add_no_progress, writable_file
from bevbert_jax.errors import DataError


def add_arguments(p) -> None:
    p.add_argument("--export", required=True, help="the export folder to read")
    p.add_argument("--out", required=True, help="the state dict file to write (.npz, .pt, .pth)")
    p.add_argument("--layout", choices=("pretrain", "finetune", "canonical"), default=None)
    add_no_progress(p)  # accepted as every long command does; the export draws no bar


def run(args) -> int:
    import numpy as np  # lazy: start-up

    from bevbert_jax import convert, fileio  # lazy: start-up
    from bevbert_jax import export as export_lib  # lazy: start-up

    out = writable_file("--out", args.out, "model.npz")
    if out.suffix not in (".npz", ".pt", ".pth"):
        raise DataError(f"--out {out}: give a .npz, .pt or .pth file name")
    if out.exists():
        raise DataError(f"--out {out} exists; remove it or give another name")
    params, cfg, _ = export_lib.load_export(args.export)
    layout = args.layout or ("finetune" if cfg.get("stage") == "finetune" else "pretrain")
    sd = convert.to_torch(params, layout=layout)
    tmp = out.with_name(f".{out.name}.tmp")
    if out.suffix == ".npz":
        with open(tmp, "wb") as f:
            np.savez(f, **sd)
    else:
        try:
            import torch  # optional: torch
        except ImportError:
            raise DataError(
                f"--out {out}: writing PyTorch files needs torch (pip install -e '.[torch]'); "
                "or write a .npz"
            ) from None
        obj = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sd.items()}
        torch.save({"vln_bert": {"state_dict": obj}} if layout == "finetune" else obj, tmp)
    tmp.replace(out)
    fileio.fsync_dir(Path(out).parent)
    print(f"wrote {out}: {len(sd)} tensors in the {layout} layout")
    return 0
