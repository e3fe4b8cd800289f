"""The names the configs, the model, the batch layout and the map builders share, said once.

Pure python (no jax, no numpy): the config checks, the numpy map stages and the model all import
these tables, and nothing else spells the literals.

- :data:`TASKS`: the pre-training / fine-tuning tasks; :data:`TASK_ALIASES` the reference's
  names for them (it calls HSAP ``sap``, MSI ``masksem``; ``nav`` is fine-tuning navigation).
- :data:`MAP_VARIANTS`: ``model.map_variant`` values and which maps each has;
  :func:`runnable_tasks` says which tasks a variant (with or without objects) can run.
- :data:`GASA_DISTANCES`, :data:`VIEW_ANGLE_FRAMES`, :data:`FUSIONS`, :data:`FUSION_RULES`,
  :data:`DTYPES`, :data:`KERNELS`, :data:`DATASETS`: the other enumerated config values.
"""

from __future__ import annotations

from collections.abc import Iterable

TASKS = ("mlm", "hsap", "msi", "mrc", "og")
TASK_ALIASES = {"sap": "hsap", "masksem": "msi", "nav": "hsap"}
KNOWN_TASK_NAMES = TASKS + tuple(TASK_ALIASES)

MAP_VARIANTS = ("hybrid", "topo", "metric")
HAS_TOPO = frozenset({"hybrid", "topo"})
HAS_METRIC = frozenset({"hybrid", "metric"})

# What each task's forward needs besides the text: "metric" = the metric map (the variant has a
# metric encoder), "objects" = REVERIE object tokens (model.obj_feat_dim > 0).
TASK_NEEDS: dict[str, frozenset[str]] = {
    "mlm": frozenset(),
    "hsap": frozenset(),
    "msi": frozenset({"metric"}),
    "mrc": frozenset({"metric", "objects"}),
    "og": frozenset({"metric", "objects"}),
}

GASA_DISTANCES = ("full", "partial")  # scan-graph shortest paths | the agent's observed graph
VIEW_ANGLE_FRAMES = ("agent", "world")  # view headings relative to the agent | absolute
FUSIONS = ("dynamic", "fixed")  # HSAP gate: sigmoid FFN | 0.5
FUSION_RULES = ("paper", "reference")  # HSAP fusion: paper Eq. 4 | the authors' code
DTYPES = ("float32", "bfloat16")
# model.kernels: CPU tricks | the accelerators' own kernels | by jax.default_backend()
KERNELS = ("auto", "cpu", "accelerator")
DATASETS = ("synthetic", "r2r", "rxr", "reverie")


def canonical_task(name: str) -> str:
    """Task name with the reference's aliases resolved (``sap`` -> ``hsap`` ...)."""
    return TASK_ALIASES.get(name, name)


def canonical_tasks(names: Iterable[str]) -> tuple[str, ...]:
    """Canonical names of ``names``, in order, without repeats."""
    out: list[str] = []
    for n in names:
        c = canonical_task(n)
        if c not in out:
            out.append(c)
    return tuple(out)


def variant_has(variant: str) -> frozenset[str]:
    """The maps a variant has: a subset of ``{"topo", "metric"}``."""
    return frozenset(k for k, s in (("topo", HAS_TOPO), ("metric", HAS_METRIC)) if variant in s)


def runnable_tasks(variant: str, objects: bool) -> tuple[str, ...]:
    """The tasks whose forward a model of ``variant`` (with or without objects) can run."""
    have = variant_has(variant) | ({"objects"} if objects else set())
    return tuple(t for t in TASKS if TASK_NEEDS[t] <= have)


def unrunnable(names: Iterable[str], variant: str, objects: bool) -> dict[str, list[str]]:
    """``{task: [what it lacks]}`` for the tasks of ``names`` that cannot run; unknown names
    are left to the caller."""
    have = variant_has(variant) | ({"objects"} if objects else set())
    out = {}
    for n in names:
        c = canonical_task(n)
        if c in TASK_NEEDS and not TASK_NEEDS[c] <= have:
            out[n] = sorted(TASK_NEEDS[c] - have)
    return out
