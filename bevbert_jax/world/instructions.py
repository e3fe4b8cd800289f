"""Instruction datasets: R2R, R2R ``_enc``, pre-training JSONL, RxR, REVERIE, Prevalent.

Every reader returns one :class:`InstrItem` per instruction, with a stable ``instr_id``:

- ``r2r``: JSON list of ``{scan, path_id, path, heading, instructions[, distance]}``; the text
  is tokenized. ``instr_id = {path_id}_{k}``.
- ``r2r_enc``: the same plus ``instr_encodings`` (one list per instruction), used as they are.
- ``prevalent``: R2R-like augmentation JSON with ``instr_encodings`` or ``instructions``.
- ``pretrain_jsonl``: JSON lines ``{instr_id, scan, path, heading, instr_encoding}`` (the
  authors' pre-training ``*_enc.jsonl``); ``instr_id`` is the file's.
- ``reverie_jsonl``: the same for REVERIE (``pretrain/REVERIE_{split}_enc.jsonl``, with
  ``pos_vps``): ``instr_id`` is ``{path_id}_{objId}_{k}`` and names the target object, as the
  authors' ``pretrain_src/data/dataset.py`` reads it.
- ``rxr``: RxR guide JSON lines ``{instruction_id, path_id, scan, path, heading, instruction,
  language, ...[, instr_encoding]}``; ``instr_id = {path_id}_{instruction_id}``.
- ``reverie``: JSON list of ``{id, path_id, scan, path, heading, instructions, objId}``;
  ``instr_id = {path_id}_{objId}_{k}`` (test records, without ``objId``: ``{id}_{k}``).

``k`` is the instruction's position in its record. Two departures from a bare
``{path_id}_{k}``, both the authors' (DUET / BEVBert) conventions that the official evaluators
and submission files key on:

- **RxR** records hold one instruction each and a path's instructions are spread over
  languages (and files), so a per-path ordinal would change with the language filter. The
  global ``instruction_id`` is used as ``k`` instead: ``{path_id}_{instruction_id}`` is stable
  whichever subset is loaded, and the evaluator's ``instruction_id`` is its suffix (also kept in
  ``extra['instruction_id']``). Test records without ``path_id`` use ``str(instruction_id)``.
- **REVERIE** has several target objects per path, so ``path_id`` is not unique per record;
  the record ``id`` (``{path_id}_{objId}``) takes its place.

Text is tokenized with the given tokenizer (default: the packaged BERT-uncased WordPiece) in one
``encode_batch`` call per file; every encoding, read or computed, is truncated to ``max_len``
keeping its closing ``[SEP]``/``</s>`` last. Files may be gzip-compressed (``.gz``).

:func:`check_paths` reports every path step that is not an edge of the navigation graph.
:func:`load_bboxes` reads REVERIE's ``BBoxes.json[.gz]`` (objects visible from each viewpoint).
"""

from __future__ import annotations

import gzip
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from bevbert_jax.errors import DataError
from bevbert_jax.world import layout
from bevbert_jax.world.tokenizers import (
    BertTokenizer,
    SentencePieceTokenizer,
    Tokenizer,
    default_vocab_path,
    load_tokenizer,
    truncate,
)

__all__ = [
    "DATASETS",
    "BadStep",
    "BertTokenizer",
    "InstrItem",
    "SentencePieceTokenizer",
    "Tokenizer",
    "annotation_path",
    "check_paths",
    "default_vocab_path",
    "load_annotations",
    "load_bboxes",
    "load_tokenizer",
    "object_viewpoints",
    "read_pretrain_jsonl",
    "read_prevalent",
    "read_r2r",
    "read_r2r_enc",
    "read_reverie",
    "read_rxr",
    "truncate",
]

DATASETS = ("r2r", "r2r_enc", "pretrain_jsonl", "reverie_jsonl", "rxr", "reverie", "prevalent")


@dataclass
class InstrItem:
    """One instruction with its expert path.

    Attributes:
      instr_id: stable id (see the module docstring), unique within a file.
      path_id: the path's id as a string (R2R/REVERIE integers are converted with ``str``).
      scan: Matterport scan id.
      path: viewpoint ids of the expert path (the test splits hold only the start).
      heading: start heading in radians (clockwise from +y).
      instruction: the text ("" when the file holds only encodings).
      instr_encoding: token ids ``[CLS] ... [SEP]`` (or ``<s> ... </s>``), at most ``max_len``.
      distance: the file's path length in metres, when it gives one.
      obj_id: REVERIE target object id (``None`` elsewhere and on REVERIE test).
      extra: other fields of the record (e.g. RxR ``language``, pre-training ``pos_vps``).
    """

    instr_id: str
    path_id: str
    scan: str
    path: list[str]
    heading: float
    instruction: str
    instr_encoding: list[int]
    distance: float | None = None
    obj_id: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class BadStep(NamedTuple):
    """A path step that is not a graph edge: ``(instr_id, step, a, b)``.

    ``step`` is the index of ``a`` in the path; a viewpoint that is not an included node gives
    ``a == b == vp``; an unknown scan gives ``step == -1, a == scan, b == ""``.
    """

    instr_id: str
    step: int
    a: str
    b: str


# ---- file reading ----------------------------------------------------------------------------


def _open_text(path: Path):
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8")
    return open(path, encoding="utf-8")


def _check_file(path: str | os.PathLike) -> Path:
    p = Path(path)
    if not p.exists():
        raise DataError(
            f"annotation file {p} does not exist; check the path, or give the data "
            "root and a split name instead"
        )
    if p.is_dir():
        raise DataError(
            f"{p} is a folder; give an annotation file, or the data root and a split name instead"
        )
    return p


def _guess_dataset(record: Any) -> str | None:
    """Which reader a record's keys suggest (for error messages)."""
    if not isinstance(record, dict):
        return None
    keys = set(record)
    if "objId" in keys or ("id" in keys and "instructions" in keys):
        return "reverie"
    if "instruction_id" in keys:
        return "rxr"
    if "instr_id" in keys and "instr_encoding" in keys:
        return "pretrain_jsonl"
    if "instructions" in keys and "path_id" in keys:
        return "r2r_enc" if "instr_encodings" in keys else "r2r"
    return None


def _read_json_list(path: Path, dataset: str) -> list[dict]:
    try:
        with _open_text(path) as f:
            text = f.read()
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise DataError(f"{path} cannot be read ({e}); re-download it") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        first = text.lstrip().split("\n", 1)[0]
        try:
            guess = _guess_dataset(json.loads(first))
        except json.JSONDecodeError:
            guess = None
        if guess is not None or (e.msg == "Extra data" and first.startswith("{")):
            hint = f"use dataset={guess}" if guess else "use dataset=pretrain_jsonl or rxr"
            raise DataError(f"{path} is a JSON-lines file, not a JSON list; {hint}") from None
        raise DataError(
            f"{path} is not valid JSON ({e.msg} at line {e.lineno} column "
            f"{e.colno}); re-download or regenerate it"
        ) from None
    if isinstance(data, dict):
        guess = (
            "a REVERIE BBoxes file, use load_bboxes"
            if all(isinstance(v, dict) for v in list(data.values())[:5])
            else None
        )
        raise DataError(
            f"{path} holds a JSON object, expected a list of {dataset} records"
            f"{'; looks like ' + guess if guess else ''}"
        )
    if not isinstance(data, list):
        raise DataError(
            f"{path} holds a JSON {type(data).__name__}, expected a list of {dataset} records"
        )
    return data


def _read_jsonl(path: Path, dataset: str) -> list[dict]:
    out = []
    try:
        with _open_text(path) as f:
            for lineno, line in enumerate(f, 1):
                line = line.strip()
                if not line:
                    continue
                if lineno == 1 and line.startswith("["):
                    raise DataError(
                        f"{path} is a JSON list, not JSON lines; use dataset=r2r, "
                        "r2r_enc, reverie or prevalent"
                    )
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise DataError(
                        f"{path}:{lineno} is not valid JSON ({e.msg}); every line "
                        "must be one JSON object: re-download or regenerate "
                        "it"
                    ) from None
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise DataError(f"{path} cannot be read ({e}); re-download it") from None
    return out


def _where(path: Path, k: int, record: Any) -> str:
    rid = None
    if isinstance(record, dict):
        for key in ("instr_id", "instruction_id", "id", "path_id"):
            if key in record:
                rid = f"{key}={record[key]}"
                break
    return f"{path}: record {k}" + (f" ({rid})" if rid else "")


def _require(path: Path, k: int, record: Any, keys: Sequence[str], dataset: str) -> None:
    if not isinstance(record, dict):
        raise DataError(
            f"{_where(path, k, record)} is a {type(record).__name__}, expected an "
            f"object; is this a {dataset} file?"
        )
    missing = [key for key in keys if key not in record]
    if missing:
        guess = _guess_dataset(record)
        if (
            guess
            and guess != dataset
            and not (dataset in ("r2r", "prevalent") and guess == "r2r_enc")
        ):
            fix = f"looks like a {guess} file, use dataset={guess}"
        else:
            fix = f"a {dataset} record needs {', '.join(keys)}"
        raise DataError(f"{_where(path, k, record)} lacks {', '.join(map(repr, missing))}; {fix}")


def _path_and_heading(path: Path, k: int, record: dict) -> tuple[list[str], float]:
    p = record["path"]
    if not isinstance(p, list) or not p or not all(isinstance(v, str) for v in p):
        raise DataError(
            f"{_where(path, k, record)}: 'path' must be a non-empty list of viewpoint ids"
        )
    h = record["heading"]
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h):
        raise DataError(
            f"{_where(path, k, record)}: 'heading' must be a number (radians), got {h!r}"
        )
    return list(p), float(h)


def _encoding(path: Path, k: int, record: dict, enc: Any, max_len: int | None) -> list[int]:
    if not isinstance(enc, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) for i in enc
    ):
        raise DataError(
            f"{_where(path, k, record)}: an instruction encoding must be a list of "
            "integer token ids"
        )
    return truncate(enc, max_len)


def _distance(record: dict) -> float | None:
    d = record.get("distance")
    return float(d) if isinstance(d, (int, float)) and not isinstance(d, bool) else None


def _encode_pending(
    items: list[InstrItem], pending: list[int], tokenizer: Tokenizer | None, max_len: int | None
) -> None:
    """Fills ``instr_encoding`` of ``items[i]`` for ``i in pending`` with one batch call."""
    if not pending:
        return
    tok = tokenizer if tokenizer is not None else _default_tokenizer()
    encs = tok.encode_batch([items[i].instruction for i in pending], max_len)
    for i, enc in zip(pending, encs):
        items[i].instr_encoding = enc


_DEFAULT_TOKENIZER: BertTokenizer | None = None


def _default_tokenizer() -> BertTokenizer:
    global _DEFAULT_TOKENIZER
    if _DEFAULT_TOKENIZER is None:
        _DEFAULT_TOKENIZER = BertTokenizer()
    return _DEFAULT_TOKENIZER


def _check_unique(path: Path, items: list[InstrItem]) -> None:
    seen: set[str] = set()
    for it in items:
        if it.instr_id in seen:
            raise DataError(
                f"{path}: instruction id {it.instr_id} occurs twice; fix the file "
                "(duplicated path_id / instruction_id)"
            )
        seen.add(it.instr_id)


# ---- readers ---------------------------------------------------------------------------------


def _read_r2r_like(
    path: str | os.PathLike,
    dataset: str,
    tokenizer: Tokenizer | None,
    max_len: int | None,
    encodings: str,
) -> list[InstrItem]:
    """R2R-style JSON; ``encodings``: 'never' (tokenize), 'always' (file's), 'auto'."""
    p = _check_file(path)
    data = _read_json_list(p, dataset)
    keys = ["scan", "path_id", "path", "heading", "instructions"]
    if encodings == "always":
        keys.append("instr_encodings")
    items: list[InstrItem] = []
    pending: list[int] = []
    for k, rec in enumerate(data):
        _require(p, k, rec, keys, dataset)
        if dataset != "reverie" and "objId" in rec:
            raise DataError(
                f"{_where(p, k, rec)} has an 'objId': looks like a reverie file, "
                "use dataset=reverie"
            )
        route, heading = _path_and_heading(p, k, rec)
        instrs = rec["instructions"]
        if not isinstance(instrs, list) or not all(isinstance(s, str) for s in instrs):
            raise DataError(f"{_where(p, k, rec)}: 'instructions' must be a list of strings")
        encs = rec.get("instr_encodings") if encodings != "never" else None
        if encs is not None and (not isinstance(encs, list) or len(encs) != len(instrs)):
            raise DataError(
                f"{_where(p, k, rec)}: 'instr_encodings' must be a list with one "
                f"encoding per instruction ({len(instrs)})"
            )
        path_id = str(rec["path_id"])
        for j, text in enumerate(instrs):
            enc = _encoding(p, k, rec, encs[j], max_len) if encs is not None else []
            items.append(
                InstrItem(
                    instr_id=f"{path_id}_{j}",
                    path_id=path_id,
                    scan=rec["scan"],
                    path=route,
                    heading=heading,
                    instruction=text,
                    instr_encoding=enc,
                    distance=_distance(rec),
                )
            )
            if encs is None:
                pending.append(len(items) - 1)
    _encode_pending(items, pending, tokenizer, max_len)
    _check_unique(p, items)
    return items


def read_r2r(
    path: str | os.PathLike, tokenizer: Tokenizer | None = None, max_len: int | None = 80
) -> list[InstrItem]:
    """Reads an R2R JSON file (``R2R_{split}.json``), tokenizing every instruction.

    Args:
      path: the JSON file (optionally ``.gz``).
      tokenizer: defaults to the packaged BERT-uncased :class:`BertTokenizer`.
      max_len: encodings are truncated to this many ids (``None``: no limit).

    Returns:
      One item per instruction, ``instr_id = f"{path_id}_{k}"``.
    """
    return _read_r2r_like(path, "r2r", tokenizer, max_len, encodings="never")


def read_r2r_enc(path: str | os.PathLike, max_len: int | None = 80) -> list[InstrItem]:
    """Reads an R2R-style ``_enc`` JSON file, using its ``instr_encodings`` lists as they are
    (truncated to ``max_len`` with the last id kept)."""
    return _read_r2r_like(path, "r2r_enc", None, max_len, encodings="always")


def read_prevalent(
    path: str | os.PathLike, tokenizer: Tokenizer | None = None, max_len: int | None = 80
) -> list[InstrItem]:
    """Reads Prevalent-style augmentation (R2R-like JSON): the file's ``instr_encodings`` when
    it has them, otherwise its ``instructions`` tokenized with ``tokenizer``."""
    return _read_r2r_like(path, "prevalent", tokenizer, max_len, encodings="auto")


def read_reverie(
    path: str | os.PathLike, tokenizer: Tokenizer | None = None, max_len: int | None = 80
) -> list[InstrItem]:
    """Reads a REVERIE JSON file (``REVERIE_{split}[_enc].json``).

    Uses ``instr_encodings`` when present, otherwise tokenizes ``instructions``. ``obj_id`` is
    the integer ``objId`` (``None`` on the test split, which has neither ``objId`` nor
    ``path_id``); ``instr_id`` is ``{path_id}_{objId}_{k}`` (``{id}_{k}`` on test).
    """
    p = _check_file(path)
    data = _read_json_list(p, "reverie")
    items: list[InstrItem] = []
    pending: list[int] = []
    for k, rec in enumerate(data):
        _require(p, k, rec, ["id", "scan", "path", "heading", "instructions"], "reverie")
        route, heading = _path_and_heading(p, k, rec)
        instrs = rec["instructions"]
        if not isinstance(instrs, list) or not all(isinstance(s, str) for s in instrs):
            raise DataError(f"{_where(p, k, rec)}: 'instructions' must be a list of strings")
        encs = rec.get("instr_encodings")
        if encs is not None and (not isinstance(encs, list) or len(encs) != len(instrs)):
            raise DataError(
                f"{_where(p, k, rec)}: 'instr_encodings' must be a list with one "
                f"encoding per instruction ({len(instrs)})"
            )
        if "objId" in rec and rec["objId"] is not None:
            try:
                obj_id = int(rec["objId"])
            except (TypeError, ValueError):
                raise DataError(
                    f"{_where(p, k, rec)}: 'objId' must be an integer, got {rec['objId']!r}"
                ) from None
            path_id = str(rec.get("path_id", str(rec["id"]).rsplit("_", 1)[0]))
            stem = f"{path_id}_{obj_id}"
        else:
            obj_id = None
            path_id = str(rec.get("path_id", rec["id"]))
            stem = str(rec["id"])
        for j, text in enumerate(instrs):
            enc = _encoding(p, k, rec, encs[j], max_len) if encs is not None else []
            items.append(
                InstrItem(
                    instr_id=f"{stem}_{j}",
                    path_id=path_id,
                    scan=rec["scan"],
                    path=route,
                    heading=heading,
                    instruction=text,
                    instr_encoding=enc,
                    distance=_distance(rec),
                    obj_id=obj_id,
                    extra={"id": str(rec["id"])},
                )
            )
            if encs is None:
                pending.append(len(items) - 1)
    _encode_pending(items, pending, tokenizer, max_len)
    _check_unique(p, items)
    return items


_PRETRAIN_KEYS = ("instr_id", "scan", "path", "heading", "instr_encoding")


def read_pretrain_jsonl(
    path: str | os.PathLike, max_len: int | None = 80, objects: bool = False
) -> list[InstrItem]:
    """Reads pre-training JSON lines (``{instr_id, scan, path, heading, instr_encoding}`` per
    line, as the authors' ``*_enc.jsonl``).

    ``path_id`` is the record's ``path_id`` if any, else ``instr_id`` without its last
    ``_k``; ``objId`` becomes ``obj_id``; other keys (``pos_vps``, ...) go to ``extra``.
    ``objects`` (REVERIE): ``instr_id`` is ``{path_id}_{objId}_{k}``, the target object's id
    its middle part where the record has no ``objId``, ``path_id`` its first.
    """
    p = _check_file(path)
    data = _read_jsonl(p, "pretrain_jsonl")
    items = []
    for k, rec in enumerate(data):
        _require(p, k, rec, _PRETRAIN_KEYS, "pretrain_jsonl")
        route, heading = _path_and_heading(p, k, rec)
        instr_id = str(rec["instr_id"])
        path_id = str(rec.get("path_id", instr_id.rsplit("_", 1)[0]))
        obj = rec.get("objId")
        if objects:
            parts = instr_id.split("_")
            if len(parts) != 3 or not parts[1].isdigit():
                raise DataError(
                    f"{_where(p, k, rec)}: a REVERIE pre-training instr_id is "
                    f"{{path_id}}_{{objId}}_{{k}} (the target object's id in the middle), "
                    f"got {instr_id!r}"
                )
            path_id = str(rec.get("path_id", parts[0]))
            obj = parts[1] if obj is None else obj
        try:
            obj_id = int(obj) if obj is not None else None
        except (TypeError, ValueError):
            raise DataError(
                f"{_where(p, k, rec)}: 'objId' must be an integer, got {obj!r}"
            ) from None
        extra = {
            key: v
            for key, v in rec.items()
            if key not in (*_PRETRAIN_KEYS, "path_id", "instruction", "distance", "objId")
        }
        items.append(
            InstrItem(
                instr_id=instr_id,
                path_id=path_id,
                scan=rec["scan"],
                path=route,
                heading=heading,
                instruction=str(rec.get("instruction", "")),
                instr_encoding=_encoding(p, k, rec, rec["instr_encoding"], max_len),
                distance=_distance(rec),
                obj_id=obj_id,
                extra=extra,
            )
        )
    _check_unique(p, items)
    return items


def _language_ok(lang: str, languages: Sequence[str] | None) -> bool:
    if not languages:
        return True
    return any(lang == want or lang.split("-")[0] == want for want in languages)


def read_rxr(
    path: str | os.PathLike,
    tokenizer: Tokenizer | None = None,
    max_len: int | None = 200,
    languages: Sequence[str] | None = None,
) -> list[InstrItem]:
    """Reads RxR guide JSON lines (``rxr_{split}_guide.jsonl[.gz]`` or the authors'
    ``*_guide_enc_xlmr.jsonl``).

    Args:
      path: the JSONL file.
      tokenizer: needed only for records without ``instr_encoding``; RxR uses XLM-R's
        sentencepiece model (``SentencePieceTokenizer(model_path)``).
      max_len: truncation length (the authors use 200 for RxR).
      languages: keep only these languages (``"en"`` matches ``en-US`` and ``en-IN``).

    Returns:
      One item per record, ``instr_id = f"{path_id}_{instruction_id}"`` (see the module
      docstring); ``extra`` keeps ``instruction_id``, ``language`` and the other scalar fields.
    """
    p = _check_file(path)
    data = _read_jsonl(p, "rxr")
    items: list[InstrItem] = []
    pending: list[int] = []
    for k, rec in enumerate(data):
        _require(p, k, rec, ["instruction_id", "scan", "path", "heading"], "rxr")
        if not _language_ok(str(rec.get("language", "")), languages):
            continue
        route, heading = _path_and_heading(p, k, rec)
        iid = rec["instruction_id"]
        if "path_id" in rec:
            path_id = str(rec["path_id"])
            instr_id = f"{path_id}_{iid}"
        else:
            path_id = instr_id = str(iid)
        text = rec.get("instruction", "")
        if "instr_encoding" in rec:
            enc = _encoding(p, k, rec, rec["instr_encoding"], max_len)
        elif "instruction" in rec:
            enc = []
        else:
            raise DataError(
                f"{_where(p, k, rec)} has neither 'instruction' nor "
                "'instr_encoding'; is this an RxR guide file?"
            )
        extra = {
            key: v
            for key, v in rec.items()
            if key
            not in (
                "path_id",
                "scan",
                "path",
                "heading",
                "instruction",
                "instr_encoding",
                "timed_instruction",
            )
        }
        items.append(
            InstrItem(
                instr_id=instr_id,
                path_id=path_id,
                scan=rec["scan"],
                path=route,
                heading=heading,
                instruction=str(text),
                instr_encoding=enc,
                distance=_distance(rec),
                extra=extra,
            )
        )
        if not enc and "instr_encoding" not in rec:
            pending.append(len(items) - 1)
    if pending and tokenizer is None:
        raise DataError(
            f"{p}: RxR records without 'instr_encoding' need a tokenizer; pass "
            "tokenizer=SentencePieceTokenizer('<xlm-roberta>/sentencepiece.bpe.model')"
        )
    _encode_pending(items, pending, tokenizer, max_len)
    _check_unique(p, items)
    return items


# ---- split names -----------------------------------------------------------------------------


def _check_dataset(dataset: str) -> None:
    if dataset not in DATASETS:
        raise DataError(f"unknown dataset {dataset!r}; use one of {', '.join(DATASETS)}")


def annotation_path(root: str | os.PathLike, dataset: str, split: str) -> Path:
    """The annotation file of ``split`` under a data root, by the datasets' real file names
    (e.g. ``root/R2R/R2R_val_seen.json``, ``root/REVERIE/REVERIE_train.json``)."""
    _check_dataset(dataset)
    root = Path(root)
    if not root.is_dir():
        raise DataError(
            f"data root {root} does not exist; pass the folder holding R2R/, REVERIE/, RxR/"
        )
    tried = [root / pattern.format(split=split) for pattern in layout.OUR_ANNOTATIONS[dataset]]
    for cand in tried:
        if cand.is_file():
            return cand
    raise DataError(
        f"no {dataset} file for split {split!r} under {root} (tried "
        f"{', '.join(str(t.relative_to(root)) for t in tried)}); check the split "
        "name or pass the file path"
    )


def load_annotations(
    path: str | os.PathLike,
    dataset: str = "r2r",
    tokenizer: Tokenizer | None = None,
    max_len: int | None = 80,
    *,
    split: str | None = None,
    languages: Sequence[str] | None = None,
) -> list[InstrItem]:
    """Reads an instruction file of any supported dataset.

    Args:
      path: the file, or with ``split`` the data root (``root/R2R/R2R_{split}.json``, ...).
      dataset: one of :data:`DATASETS`.
      tokenizer: for records that hold text only (default BERT-uncased; RxR needs one).
      max_len: encodings are truncated to this many ids, closing token kept (``None``: no cut).
      split: resolve ``path`` as a data root with :func:`annotation_path`.
      languages: RxR only: keep these languages.

    Returns:
      One :class:`InstrItem` per instruction, in file order.

    Raises:
      DataError: missing file, malformed JSON, missing keys or a file of another dataset.
    """
    _check_dataset(dataset)
    if split is not None:
        path = annotation_path(path, dataset, split)
    if dataset == "r2r":
        return read_r2r(path, tokenizer, max_len)
    if dataset == "r2r_enc":
        return read_r2r_enc(path, max_len)
    if dataset == "prevalent":
        return read_prevalent(path, tokenizer, max_len)
    if dataset in ("pretrain_jsonl", "reverie_jsonl"):
        return read_pretrain_jsonl(path, max_len, objects=dataset == "reverie_jsonl")
    if dataset == "rxr":
        return read_rxr(path, tokenizer, max_len, languages)
    return read_reverie(path, tokenizer, max_len)


# ---- path checks -----------------------------------------------------------------------------


def check_paths(items: Iterable[InstrItem], scenes: Any, strict: bool = False) -> list[BadStep]:
    """Every path step that is not an edge of the scan's navigation graph, by instruction id.

    Args:
      items: instructions (paths shared by several instructions are checked once).
      scenes: a :class:`bevbert_jax.world.scenes.Scenes` (anything with ``scan in scenes`` and
        ``scenes[scan] -> NavGraph``).
      strict: raise instead of returning when a bad step is found.

    Returns:
      :class:`BadStep` tuples ``(instr_id, step, a, b)`` in item order; empty when all is well.

    Raises:
      DataError: in strict mode, listing the bad steps.
    """
    bad: list[BadStep] = []
    cache: dict[tuple[str, tuple[str, ...]], list[tuple[int, str, str]]] = {}
    for it in items:
        key = (it.scan, tuple(it.path))
        steps = cache.get(key)
        if steps is None:
            if it.scan not in scenes:
                steps = [(-1, it.scan, "")]
            else:
                steps = [(int(k), a, b) for k, a, b in scenes[it.scan].bad_steps(it.path)]
            cache[key] = steps
        bad.extend(BadStep(it.instr_id, k, a, b) for k, a, b in steps)
    if strict and bad:
        shown = "; ".join(
            f"{b.instr_id} step {b.step}: "
            + (
                f"unknown scan {b.a}"
                if b.step < 0
                else f"{b.a} not a node"
                if b.a == b.b
                else f"{b.a} -> {b.b}"
            )
            for b in bad[:5]
        )
        more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
        raise DataError(
            f"{len(bad)} path steps are not graph edges: {shown}{more}; fix the "
            "annotations or the connectivity folder"
        )
    return bad


# ---- REVERIE objects -------------------------------------------------------------------------


def load_bboxes(path: str | os.PathLike) -> dict[str, dict[str, dict[str, Any]]]:
    """Reads REVERIE's ``BBoxes.json[.gz]``: objects visible from each viewpoint.

    Returns:
      ``{"{scan}_{vp}": {obj_id (str): {"name": str, "visible_pos": [view indices 0..35],
      "bbox2d": [[x, y, w, h] per visible view]}}}``.

    Raises:
      DataError: missing file, malformed JSON or another layout.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(
            f"REVERIE bounding boxes {p} do not exist; pass BBoxes.json or "
            "BBoxes.json.gz from the REVERIE release"
        )
    try:
        with _open_text(p) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(
            f"{p} is not valid JSON ({e.msg} at line {e.lineno}); re-download it"
        ) from None
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise DataError(f"{p} cannot be read ({e}); re-download it") from None
    if not isinstance(data, dict):
        raise DataError(
            f"{p} holds a JSON {type(data).__name__}, expected an object "
            "{scan_vp: {objId: {name, visible_pos, bbox2d}}}; is it BBoxes.json?"
        )
    for key, objs in data.items():
        if "_" not in key or not isinstance(objs, dict):
            raise DataError(
                f"{p}: entry {key!r} is not '{{scan}}_{{vp}}' -> objects; is it "
                "REVERIE's BBoxes.json?"
            )
        for oid, info in objs.items():
            if not isinstance(info, dict) or "visible_pos" not in info:
                raise DataError(
                    f"{p}: object {oid} of {key} lacks 'visible_pos'; is it REVERIE's BBoxes.json?"
                )
    return data


def object_viewpoints(bboxes: dict[str, dict[str, dict[str, Any]]]) -> dict[str, list[str]]:
    """``{"{scan}_{obj_id}": [viewpoints that see it]}`` (REVERIE's goal viewpoints)."""
    out: dict[str, list[str]] = {}
    for key, objs in bboxes.items():
        scan, vp = key.split("_", 1)
        for oid, info in objs.items():
            if info.get("visible_pos"):
                out.setdefault(f"{scan}_{oid}", []).append(vp)
    return out
