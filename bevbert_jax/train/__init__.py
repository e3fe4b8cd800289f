"""The training layer both stages share (pre-training and fine-tuning supply their loss, data
and evaluation):

- :mod:`~bevbert_jax.train.state`: the train state, its init, shapes and shardings, the sharded
  fresh (or LXMERT-converted) state;
- :mod:`~bevbert_jax.train.start`: where a run starts from (resume, export, state dict, scratch);
- :mod:`~bevbert_jax.train.optim`: the optimiser and its learning-rate schedule;
- :mod:`~bevbert_jax.train.update`: the jitted update step built from a stage's loss;
- :mod:`~bevbert_jax.train.best`: the best parameters so far (``W/best``, ``W/best.json``);
- :mod:`~bevbert_jax.train.loop`: the one loop (step, log, evaluate, checkpoint, best) over a
  stage that pre-training and fine-tuning implement.
"""
