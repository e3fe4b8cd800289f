"""The paper's ablations (Tables 5-8) as sweeps of ``configs/synthetic.py``; one file a table.

Each file serves both stages of ``bevbert-jax demo`` like ``configs/synthetic.py`` (whose
``get_config`` it calls), turns the demo's baseline agents off (an ablation run fine-tunes only
the main agent) and lists its grid in ``sweep(add)``::

    python launch/sweep.py --config configs/ablations/kappa.py --command demo --workdir runs/kappa --run
    python launch/collect_ablations.py --runs runs/kappa --out runs/kappa/table.md
"""
