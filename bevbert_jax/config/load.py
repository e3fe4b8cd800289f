"""Loading, overriding, validating and saving experiment configs.

A config is named by a spec ``PATH_OR_NAME[:ARG]``: a path to a python file with
``get_config(arg)`` (e.g. ``configs/pretrain_r2r.py:map_scale=11,kappa=2``) or the bare name of
one of the packaged configs (``synthetic``, ``tiny``...). Single fields are overridden with
``--config.a.b=value`` strings. Configs come back locked: assigning or overriding a key that does
not exist is an error that lists the valid keys.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import importlib.util
import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import ml_collections

from bevbert_jax.config import checks as config_checks
from bevbert_jax.config import defaults as base
from bevbert_jax.errors import ConfigError

PACKAGED_CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def resolve_config_path(name: str) -> Path:
    """Returns the config file for a path or a packaged config name."""
    p = Path(name)
    if p.suffix == ".py" and p.is_file():
        return p
    for cand in (
        PACKAGED_CONFIG_DIR / name,
        PACKAGED_CONFIG_DIR / f"{name}.py",
        PACKAGED_CONFIG_DIR / p.name,
    ):
        if cand.is_file() and cand.suffix == ".py" and not cand.name.startswith("_"):
            return cand
    available = sorted(
        f.stem
        for f in PACKAGED_CONFIG_DIR.glob("*.py")
        if not f.name.startswith("_") and f.stem != "common"
    )
    if p.is_file():  # e.g. a run's resolved config.json: a record, not a config file
        raise ConfigError(
            f"config file {name!r} is not a Python config; give a .py file with "
            "get_config(arg) or a packaged config name, with --config.KEY=VALUE overrides (a "
            "run's config.json records what it resolved to; it cannot be loaded as a config)"
        )
    raise ConfigError(
        f"config file {name!r} not found; give a path to a .py file with get_config(arg) or one "
        f"of the packaged configs: {', '.join(available)}"
    )


def _import_file(path: Path):
    mod_name = f"_bevbert_config_{path.stem}_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"cannot import config file {path}")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as e:
        raise ConfigError(f"config file {path} failed to import: {type(e).__name__}: {e}") from e
    return module


def load_module(spec: str):
    """Imports the config file named by ``spec`` (``PATH[:ARG]``); returns (module, arg)."""
    name, _, arg = spec.partition(":")
    path = resolve_config_path(name)
    module = _import_file(path)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {path} has no get_config(arg) function")
    return module, (arg or None)


def parse_value(text: str, current: Any) -> Any:
    """Parses an override string into the type of the field it replaces."""
    if isinstance(current, bool):
        low = text.strip().lower()
        if low in ("true", "1", "yes"):
            return True
        if low in ("false", "0", "no"):
            return False
        raise ConfigError(f"expected a boolean (true/false), got {text!r}")
    if isinstance(current, int):
        try:
            return int(text)
        except ValueError:
            try:
                f = float(text)
            except ValueError:
                raise ConfigError(f"expected an integer, got {text!r}") from None
            if not math.isfinite(f) or f != int(f):
                raise ConfigError(f"expected an integer, got {text!r}") from None
            return int(f)
    if isinstance(current, float):
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):  # lr=inf or nan trains on NaNs from the first step
            raise ConfigError(f"expected a finite number, got {text!r}")
        return value
    if isinstance(current, str):
        return text
    if current is None or isinstance(current, (tuple, list, dict)):
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            if current is None:
                return text
            if isinstance(current, (tuple, list)) and all(isinstance(x, str) for x in current):
                # a list of names: a,b,c (what a shell user types) is ('a', 'b', 'c')
                value = [w.strip() for w in text.split(",") if w.strip()]
                return tuple(value) if isinstance(current, tuple) else value
            example = ",".join(map(str, current)) if isinstance(current, (tuple, list)) else ""
            raise ConfigError(
                f"expected a value like {current!r}"
                f"{f' (or {example})' if example else ''}, got {text!r}"
            ) from None
        if isinstance(current, (tuple, list)):
            if isinstance(value, (int, float, str)) and not isinstance(value, bool):
                value = [value]  # ratios=1 is the one-entry (1,), as names=hsap is ('hsap',)
            if not isinstance(value, (tuple, list)):
                example = ",".join(map(str, current))
                raise ConfigError(
                    f"expected a sequence like {current!r} (or {example}), got {text!r}"
                )
            return tuple(value) if isinstance(current, tuple) else list(value)
        if isinstance(current, dict) and not isinstance(value, dict):
            raise ConfigError(f"expected a mapping like {current!r}, got {text!r}")
        return value
    raise ConfigError(f"cannot override a field of type {type(current).__name__}")


def _valid_keys(cfg: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    out = []
    for k, v in cfg.items():
        full = f"{prefix}{k}"
        if isinstance(v, ml_collections.ConfigDict):
            out.extend(_valid_keys(v, full + "."))
        else:
            out.append(full)
    return out


def close_keys(
    dotted: str, keys: Sequence[str], aliases: dict[str, str] | None = None, n: int = 3
) -> list[str]:
    """The valid keys nearest to a misspelt ``dotted`` key (whole key, then its last part)."""
    names = list(keys) + list(aliases or {})
    found = difflib.get_close_matches(dotted, names, n=n, cutoff=0.6)
    leaf = dotted.rsplit(".", 1)[-1]
    by_leaf: dict[str, list[str]] = {}
    for k in names:
        by_leaf.setdefault(k.rsplit(".", 1)[-1], []).append(k)
    for m in difflib.get_close_matches(leaf, list(by_leaf), n=n, cutoff=0.7):
        found += [k for k in by_leaf[m] if k not in found]
    return found[: n + 2]


def unknown_key_message(
    cfg: ml_collections.ConfigDict,
    dotted: str,
    what: str = "",
    aliases: dict[str, str] | None = None,
) -> str:
    """``unknown config key ...``: the nearest valid keys and how to list them all.

    ``aliases`` are the short names a ``CONFIG:key=value`` variant accepts (``kappa``, ...);
    given, they are suggested too; otherwise the message says where they work.
    """
    keys = _valid_keys(cfg)
    variant = aliases is not None
    close = close_keys(dotted, keys, aliases if variant else None)
    msg = f"unknown config key {what or repr(dotted)}"
    if close:
        msg += f"; did you mean {' or '.join(close)}?"
    msg += f" ({len(keys)} keys: bevbert-jax config --config CONFIG lists them"
    names = aliases if variant else base.ALIASES
    if variant:
        msg += f"; short names: {', '.join(f'{a}={b}' for a, b in names.items())})"
    else:
        msg += (
            f"; the short names {', '.join(names)} work only after the config file, as in "
            "CONFIG:kappa=2)"
        )
    return msg


def _parse_arg_string(arg: str | None) -> dict[str, str]:
    """Parses ``a=1,b.c=x`` into a dict; a bare word ``w`` becomes ``{w: 'True'}``."""
    if not arg:
        return {}
    out = {}
    for part in arg.split(","):
        part = part.strip()
        if not part:
            continue
        key, eq, value = part.partition("=")
        out[key.strip()] = value.strip() if eq else "True"
    return out


def apply_override(
    cfg: ml_collections.ConfigDict, dotted: str, text: str, aliases: dict[str, str] | None = None
) -> None:
    """Sets ``cfg.<dotted>`` from a string, keeping the field's type; unknown keys fail (the
    message suggests the nearest keys, and ``aliases``, the variant's short names, if given)."""
    parts = dotted.split(".")
    node = cfg
    for i, p in enumerate(parts[:-1]):
        if p in node and not isinstance(node[p], ml_collections.ConfigDict):
            raise ConfigError(
                f"{'.'.join(parts[: i + 1])!r} is a value, not a group (in "
                f"{dotted}={text}); set --config.{'.'.join(parts[: i + 1])}=VALUE"
            )
        if p not in node:
            raise ConfigError(
                unknown_key_message(
                    cfg, dotted, f"{'.'.join(parts[: i + 1])!r} (in {dotted}={text})", aliases
                )
            )
        node = node[p]
    leaf = parts[-1]
    if leaf not in node:
        raise ConfigError(unknown_key_message(cfg, dotted, aliases=aliases))
    if isinstance(node[leaf], ml_collections.ConfigDict):
        raise ConfigError(f"{dotted!r} is a group, not a value; set one of its fields")
    try:
        value = parse_value(text, node[leaf])
    except ConfigError as e:
        raise ConfigError(f"--config.{dotted}: {e}") from None
    with node.unlocked():
        node[leaf] = value


def _get(cfg: ml_collections.ConfigDict, dotted: str) -> Any:
    node = cfg
    for p in dotted.split("."):
        node = node[p]
    return node


def apply_overrides(cfg: ml_collections.ConfigDict, overrides: Sequence[tuple[str, str]]) -> None:
    """Applies ``(dotted key, text)`` overrides in order; fails on contradictory ones.

    Keys tied by a FieldReference (e.g. ``model.map_scale`` and ``maps.map_scale``) are one
    value: overriding both with different values is an error naming both (not last-wins);
    the same value twice is fine. The same key given twice keeps the later value.
    """
    done: list[tuple[str, str, Any]] = []
    for key, text in overrides:
        apply_override(cfg, key, text)
        done = [d for d in done if d[0] != key]  # the same key twice: the later one wins
        for k, t, v in done:
            if _get(cfg, k) != v:
                raise ConfigError(
                    f"contradictory overrides: {k}={t} and {key}={text} set one tied value "
                    f"({k} and {key} share a FieldReference in the config); give one of them, "
                    "or the same value to both"
                )
        done.append((key, text, _get(cfg, key)))


def load_config(
    spec: str,
    overrides: Iterable[str] | dict[str, Any] = (),
    validate_config: bool = True,
    stage: str | None = None,
) -> ml_collections.ConfigDict:
    """Loads ``PATH[:ARG]``, applies ``key=value`` overrides, locks and validates it.

    Args:
      spec: config file path or packaged name, optionally ``:arg`` passed to get_config.
      overrides: strings ``a.b=value`` (as from ``--config.a.b=value``) or a dict.
      validate_config: run :func:`validate` (default True).
      stage: the command's stage (``pretrain`` / ``finetune``): a file that serves several
        stages (a module-level ``STAGES`` tuple, e.g. ``configs/synthetic.py``) is loaded with
        ``stage=<stage>`` in its variant unless the variant names one; a config of another
        stage is refused, naming the file to use instead.

    Returns:
      The locked config.
    """
    module, arg = load_module(spec)
    if stage is not None and stage in getattr(module, "STAGES", ()):
        items = [a.strip() for a in (arg or "").split(",") if a.strip()]
        if not any(a.partition("=")[0].strip() == "stage" for a in items):
            arg = ",".join([f"stage={stage}", *items])
    cfg = module.get_config(arg)
    if not isinstance(cfg, ml_collections.ConfigDict):
        raise ConfigError(f"get_config of {spec} must return an ml_collections.ConfigDict")
    if stage is not None and cfg.get("stage", "pretrain") != stage:
        other = {"pretrain": "a *_pretrain.py", "finetune": "a *_finetune.py"}[stage]
        raise ConfigError(
            f"{spec.partition(':')[0]} is a {cfg.get('stage', 'pretrain')} config; the "
            f"{stage} command needs {other} config (or one serving both stages, e.g. "
            "configs/synthetic.py)"
        )
    cfg.lock()
    items = (
        overrides.items()
        if isinstance(overrides, dict)
        else (o.partition("=")[::2] for o in overrides)
    )
    apply_overrides(
        cfg,
        [
            (
                k[len("config.") :] if k.startswith("config.") else k,
                v if isinstance(v, str) else json.dumps(v),
            )
            for k, v in items
        ],
    )
    if validate_config:
        validate(cfg)
    return cfg


# ---------------------------------------------------------------------------------------------
# validation: every check lives in bevbert_jax.config.checks.


def validate(cfg: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Runs every config check; raises ConfigError listing all problems at once (one problem:
    one line ``invalid config: [group] message``; more: one indented line each).

    Nothing is skipped: a config that lacks a group or key is reported as such, and a check
    that raises (a bug in the check) propagates.
    """
    problems = config_checks.problems(cfg)
    if len(problems) == 1:
        raise ConfigError(f"invalid config: {problems[0]}")
    if problems:
        raise ConfigError("invalid config:\n  " + "\n  ".join(problems))
    return cfg


def to_json_dict(cfg: ml_collections.ConfigDict) -> dict:
    """The resolved config as plain JSON-able python values."""

    def conv(v):
        if isinstance(v, ml_collections.ConfigDict):
            return {k: conv(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if dataclasses.is_dataclass(v):
            return dataclasses.asdict(v)
        return v

    return conv(cfg)


def write_config(
    cfg: ml_collections.ConfigDict, workdir: str | os.PathLike, name: str = "config.json"
) -> Path:
    """Writes the resolved config to ``workdir/name`` atomically; returns the path."""
    from bevbert_jax import fileio  # start-up time: numpy, which loading a config never needs

    return fileio.write_json(Path(workdir) / name, to_json_dict(cfg), indent=2, sort_keys=True)


def from_json_dict(d: dict, fill_defaults: bool = True) -> ml_collections.ConfigDict:
    """Rebuilds a locked config from :func:`to_json_dict` output (e.g. an export's config).

    ``fill_defaults``: groups and keys that ``configs.base.base_config()`` has and ``d`` lacks
    (a config saved by an older version, before they existed) get their default values; a
    saved value is never changed.
    """
    if fill_defaults:
        d = _with_defaults(d, to_json_dict(base.base_config()))
    cfg = ml_collections.ConfigDict(d)
    cfg.lock()
    return cfg


def _with_defaults(d: dict, base: dict) -> dict:
    out = dict(d)
    for k, v in base.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = _with_defaults(out[k], v)
    return out


def split_config_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separates ``--config.a.b=v`` / ``--config.a.b v`` overrides from the other arguments."""
    rest, overrides = [], []
    i = 0
    argv = list(argv)
    while i < len(argv):
        a = argv[i]
        if a.startswith("--config."):
            key = a[2:]
            if "=" in key:
                overrides.append(key)
            elif i + 1 < len(argv):
                overrides.append(f"{key}={argv[i + 1]}")
                i += 1
            else:
                raise ConfigError(f"{a} needs a value: {a}=VALUE")
        else:
            rest.append(a)
        i += 1
    return rest, overrides


def apply_arg(
    cfg: ml_collections.ConfigDict, arg: str | None, aliases: dict[str, str] | None = None
) -> ml_collections.ConfigDict:
    """Applies a ``:key=value,...`` variant string to a config (keys may be short aliases)."""
    aliases = aliases or {}
    for k, v in _parse_arg_string(arg).items():
        apply_override(cfg, aliases.get(k, k), v, aliases)
    return cfg
