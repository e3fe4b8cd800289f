"""Instruction tokenizers: BERT-uncased WordPiece (R2R, REVERIE) and sentencepiece (RxR).

Both tokenizers share one small interface: ``tokenize(text) -> list[str]``,
``encode(text, max_len) -> list[int]`` (``[CLS] ... [SEP]`` or ``<s> ... </s>``, truncated to
``max_len`` with the closing token kept last), ``encode_batch(texts, max_len)``, ``decode(ids)``,
and the ids ``cls_id``, ``sep_id``, ``pad_id``, ``mask_id``, ``unk_id`` plus ``vocab_size``.

:class:`BertTokenizer` is BERT's WordPiece pipeline in the fast ``tokenizers``; its default
vocabulary is the BERT-uncased ``vocab.txt`` shipped in the package (30,522 tokens,
``[PAD]=0, [UNK]=100, [CLS]=101, [SEP]=102, [MASK]=103``), so synthetic and real runs share it and
LXMERT's word embeddings line up.

:class:`SentencePieceTokenizer` loads a user-supplied sentencepiece model (XLM-R's
``sentencepiece.bpe.model`` for RxR; no package ships it). With ``xlmr_ids=True`` (default) ids
follow the fairseq/XLM-R dictionary: ``<s>=0, <pad>=1, </s>=2, <unk>=3``, every other piece is its
sentencepiece id + 1 (the "fairseq offset"), and ``<mask>`` is ``num_pieces + 1``; this is what
HuggingFace's ``XLMRobertaTokenizer`` produces and what the authors' ``*_enc_xlmr.jsonl`` files
hold. With ``xlmr_ids=False`` the model's own ids are used unchanged.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Protocol

import tokenizers as hf

from bevbert_jax.errors import ConfigError, DataError
from bevbert_jax.world import layout

BERT_SPECIAL_TOKENS = ("[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]")
CORPUS = "corpus"  # data.vocab: the dataset's own word pieces, {data.root}/CORPUS_VOCAB
CORPUS_VOCAB = "vocab.txt"


class Tokenizer(Protocol):
    """What the instruction readers and example builders need from a tokenizer."""

    cls_id: int
    sep_id: int
    pad_id: int
    mask_id: int
    unk_id: int
    vocab_size: int

    def tokenize(self, text: str) -> list[str]: ...
    def encode(self, text: str, max_len: int | None = None) -> list[int]: ...
    def encode_batch(self, texts: Sequence[str], max_len: int | None = None) -> list[list[int]]: ...
    def decode(self, ids: Sequence[int]) -> str: ...


def truncate(ids: Sequence[int], max_len: int | None) -> list[int]:
    """Truncates an encoding to ``max_len`` ids, keeping its last id (``[SEP]`` / ``</s>``).

    The authors cut encodings with ``ids[:max_len]``, which drops ``[SEP]`` from long
    instructions; here the closing token always stays last.
    """
    ids = list(ids)
    if max_len is None or len(ids) <= max_len:
        return ids
    if max_len < 2:
        raise ValueError(
            f"max_len must be at least 2 to hold the start and end tokens, got {max_len}"
        )
    return ids[: max_len - 1] + ids[-1:]


def default_vocab_path() -> Path:
    """The packaged BERT-uncased vocabulary (``bevbert_jax/assets/bert_uncased_vocab.txt``)."""
    return Path(str(resources.files("bevbert_jax").joinpath("assets/bert_uncased_vocab.txt")))


def _wordpiece(vocab: dict[str, int], lowercase: bool):
    """BERT's WordPiece pipeline from ``tokenizers`` components: the BERT normaliser (clean
    text, CJK characters split, accents stripped with ``lowercase``), BERT's pre-tokeniser
    (whitespace and punctuation), WordPiece with ``[UNK]``, the ``##`` decoder and BERT's
    special tokens kept whole.

    Returns (tokenizer, compiled): on 1.x the compiled tokenizer of ``Tokenizer.compile()``,
    which alone encodes; on 0.x the tokenizer itself."""
    # BERT: a word of more than 100 characters is one [UNK] (1.x has no limit by default)
    tok = hf.Tokenizer(hf.models.WordPiece(vocab, unk_token="[UNK]", max_input_chars_per_word=100))
    tok.normalizer = hf.normalizers.BertNormalizer(
        clean_text=True, handle_chinese_chars=True, strip_accents=None, lowercase=lowercase
    )
    tok.pre_tokenizer = hf.pre_tokenizers.BertPreTokenizer()
    tok.decoder = hf.decoders.WordPiece(prefix="##")
    tok.add_special_tokens(list(BERT_SPECIAL_TOKENS))
    compile_ = getattr(tok, "compile", None)
    return (compile_(), True) if compile_ is not None else (tok, False)


class BertTokenizer:
    """BERT WordPiece tokenizer (uncased by default) built on ``tokenizers`` (0.21 and later,
    1.x included).

    Args:
      vocab_path: a BERT ``vocab.txt`` (one token per line, id = line number - 1); ``None`` or
        ``""`` uses the packaged BERT-uncased vocabulary.
      lowercase: lowercase and strip accents before WordPiece (BERT-uncased behaviour).

    Raises:
      DataError: the vocabulary file is missing or lacks one of ``[PAD] [UNK] [CLS] [SEP]
        [MASK]``.
    """

    def __init__(self, vocab_path: str | os.PathLike | None = None, lowercase: bool = True):
        path = Path(vocab_path) if vocab_path else default_vocab_path()
        if not path.is_file():
            raise DataError(
                f"vocabulary {path} does not exist; pass a BERT vocab.txt or leave "
                "the vocab empty to use the packaged BERT-uncased vocabulary"
            )
        try:
            tokens = path.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError:
            raise DataError(
                f"vocabulary {path} is not UTF-8 text; pass a BERT vocab.txt (one token per line)"
            ) from None
        index = {}
        for i, tok in enumerate(tokens):
            index.setdefault(tok.strip(), i)
        missing = [t for t in BERT_SPECIAL_TOKENS if t not in index]
        if missing:
            raise DataError(
                f"vocabulary {path} lacks {' '.join(missing)}; use a BERT vocab.txt "
                "(e.g. the packaged bert_uncased_vocab.txt) that defines "
                f"{' '.join(BERT_SPECIAL_TOKENS)}"
            )
        self.vocab_path = path
        self.lowercase = lowercase
        self.pad_id = index["[PAD]"]
        self.unk_id = index["[UNK]"]
        self.cls_id = index["[CLS]"]
        self.sep_id = index["[SEP]"]
        self.mask_id = index["[MASK]"]
        self.vocab_size = len(tokens)
        self._tok, self._compiled = _wordpiece(index, lowercase)

    def __repr__(self) -> str:
        return f"BertTokenizer({str(self.vocab_path)!r}, lowercase={self.lowercase})"

    def tokenize(self, text: str) -> list[str]:
        """WordPiece tokens of ``text`` without ``[CLS]``/``[SEP]``."""
        if self._compiled:  # tokenizers 1.x: an Encoding holds ids only
            return list(self._tok.tokenize(text, add_special_tokens=False))
        return self._tok.encode(text, add_special_tokens=False).tokens

    def encode(self, text: str, max_len: int | None = None) -> list[int]:
        """``[CLS] tokens [SEP]`` ids, at most ``max_len`` long (``[SEP]`` kept last)."""
        ids = self._tok.encode(text, add_special_tokens=False).ids
        return truncate([self.cls_id, *ids, self.sep_id], max_len)

    def encode_batch(self, texts: Sequence[str], max_len: int | None = None) -> list[list[int]]:
        """:meth:`encode` for many texts at once (parallel in the Rust tokenizer)."""
        encs = self._tok.encode_batch(list(texts), add_special_tokens=False)
        return [truncate([self.cls_id, *e.ids, self.sep_id], max_len) for e in encs]

    def decode(self, ids: Sequence[int]) -> str:
        """Text of ``ids`` with special tokens dropped and ``##`` pieces joined."""
        return self._tok.decode([int(i) for i in ids], skip_special_tokens=True)

    def id_to_token(self, i: int) -> str | None:
        return self._tok.id_to_token(int(i))

    def token_to_id(self, token: str) -> int | None:
        return self._tok.token_to_id(token)


class SentencePieceTokenizer:
    """A user-supplied sentencepiece model (XLM-R's for RxR), optionally with XLM-R ids.

    Args:
      model_path: a sentencepiece ``.model`` file.
      xlmr_ids: map ids to the fairseq/XLM-R dictionary (``<s>=0 <pad>=1 </s>=2 <unk>=3``,
        pieces = sentencepiece id + 1, ``<mask>`` = number of pieces + 1). ``False`` keeps the
        model's own ids (its bos/eos/pad/unk; ``mask_id`` is then ``vocab_size``, one past the
        model's pieces, for a model without a mask piece).

    Raises:
      DataError: the model file is missing or is not a sentencepiece model.
    """

    def __init__(self, model_path: str | os.PathLike, xlmr_ids: bool = True):
        try:
            import sentencepiece as spm  # optional: sentencepiece
        except ImportError:  # pragma: no cover - sentencepiece is a [rxr]/[dev] extra
            raise DataError(
                "the sentencepiece tokenizer needs the sentencepiece package: "
                "pip install 'bevbert-jax[rxr]'"
            ) from None
        path = Path(model_path)
        if not path.is_file():
            raise DataError(
                f"sentencepiece model {path} does not exist; pass the model file "
                "(for RxR, XLM-R's sentencepiece.bpe.model)"
            )
        sp = spm.SentencePieceProcessor()
        try:
            sp.Load(str(path))
        except (OSError, RuntimeError) as e:
            why = (str(e).strip().splitlines() or ["unreadable"])[0]
            raise DataError(
                f"{path} is not a sentencepiece model ({why}); pass a .model file "
                "(for RxR, XLM-R's sentencepiece.bpe.model)"
            ) from None
        self.model_path = path
        self.xlmr_ids = xlmr_ids
        self._sp = sp
        n = sp.GetPieceSize()
        self.num_pieces = n
        if xlmr_ids:
            self.cls_id, self.pad_id, self.sep_id, self.unk_id = 0, 1, 2, 3
            self.mask_id = n + 1
            self.vocab_size = n + 2
        else:
            self.cls_id, self.sep_id = sp.bos_id(), sp.eos_id()
            self.pad_id, self.unk_id = sp.pad_id(), sp.unk_id()
            if min(self.cls_id, self.sep_id, self.pad_id) < 0:
                raise DataError(
                    f"sentencepiece model {path} lacks a bos, eos or pad piece; "
                    "train it with bos_id/eos_id/pad_id set, or use xlmr_ids=True"
                )
            mask = sp.PieceToId("<mask>")
            has_mask = sp.IdToPiece(mask) == "<mask>"
            self.mask_id = mask if has_mask else n
            self.vocab_size = n if has_mask else n + 1

    def __repr__(self) -> str:
        return f"SentencePieceTokenizer({str(self.model_path)!r}, xlmr_ids={self.xlmr_ids})"

    def _map(self, sp_ids: Sequence[int]) -> list[int]:
        if not self.xlmr_ids:
            return list(sp_ids)
        unk = self._sp.unk_id()
        return [self.unk_id if i == unk else i + 1 for i in sp_ids]

    def tokenize(self, text: str) -> list[str]:
        """Sentencepiece pieces of ``text`` (no ``<s>``/``</s>``)."""
        return list(self._sp.EncodeAsPieces(text))

    def encode(self, text: str, max_len: int | None = None) -> list[int]:
        """``<s> pieces </s>`` ids, at most ``max_len`` long (``</s>`` kept last)."""
        ids = self._map(self._sp.EncodeAsIds(text))
        return truncate([self.cls_id, *ids, self.sep_id], max_len)

    def encode_batch(self, texts: Sequence[str], max_len: int | None = None) -> list[list[int]]:
        """:meth:`encode` for many texts."""
        return [self.encode(t, max_len) for t in texts]

    def decode(self, ids: Sequence[int]) -> str:
        """Text of ``ids``; start, end, padding and mask ids are dropped."""
        special = {self.cls_id, self.sep_id, self.pad_id, self.mask_id}
        keep = [int(i) for i in ids if int(i) not in special]
        if self.xlmr_ids:
            keep = [self._sp.unk_id() if i == self.unk_id else i - 1 for i in keep]
        return self._sp.DecodeIds(keep)


def load_tokenizer(spec: str | os.PathLike | None = None) -> BertTokenizer | SentencePieceTokenizer:
    """Tokenizer from a config value: ``""``/``None`` -> packaged BERT-uncased vocabulary,
    a ``*.model`` file -> :class:`SentencePieceTokenizer` (XLM-R ids), anything else -> a BERT
    ``vocab.txt`` for :class:`BertTokenizer`."""
    if not spec:
        return BertTokenizer()
    if str(spec).endswith(".model"):
        return SentencePieceTokenizer(spec)
    return BertTokenizer(spec)


def corpus_vocab(texts: Sequence[str]) -> list[str]:
    """A BERT ``vocab.txt``'s lines for the word pieces BERT-uncased cuts ``texts`` into.

    BERT's special tokens come first (``[PAD]`` = 0, as the model's pad id), then the
    one-character pieces, then the others, sorted: MLM's random replacements draw from the
    word ids after the one-character block (:func:`bevbert_jax.pretrain.tasks.word_id_range`).
    WordPiece's longest match over a subset of BERT's pieces that holds every piece BERT gives
    for these texts cuts them exactly as BERT does, so only the ids change.
    """
    base = BertTokenizer()
    pieces = {p for t in texts for p in base.tokenize(t)}
    pieces -= set(BERT_SPECIAL_TOKENS)
    return [*BERT_SPECIAL_TOKENS, *sorted(pieces, key=lambda p: (len(p) > 1, p))]


def tokenizer_file(cfg) -> Path:
    """The tokenizer file a config names: ``data.vocab`` or the packaged BERT-uncased vocab;
    ``data.vocab='corpus'`` is the data root's own ``vocab.txt`` (:func:`corpus_vocab`, which
    make-world writes for the synthetic world); RxR's default is XLM-R's sentencepiece model
    where the data root holds it (:func:`bevbert_jax.world.layout.vocabulary`).

    Raises:
      DataError: ``data.vocab`` names a file that does not exist or is neither a BERT
        ``vocab.txt`` (``*.txt``) nor a sentencepiece model (``*.model``).
    """
    spec = str(cfg.data.vocab or "")
    if not spec:
        xlmr = layout.vocabulary(cfg)
        return default_vocab_path() if xlmr is None else xlmr.get()
    if spec == CORPUS:
        path = Path(str(cfg.data.root)).expanduser() / CORPUS_VOCAB
        if not path.is_file():
            raise DataError(
                f"data.vocab='corpus' reads the data root's word pieces, {path}, which does "
                "not exist: make-world writes it (remake an earlier world with bevbert-jax "
                "make-world --overwrite), or set --config.data.vocab='' and "
                "--config.model.vocab_size=30522 for BERT's vocabulary"
            )
        return path
    path = Path(spec).expanduser()
    if path.suffix not in (".txt", ".model"):
        raise DataError(
            f"data.vocab={spec!r}: unknown tokenizer file type {path.suffix!r}; "
            "give a BERT vocab.txt (*.txt), a sentencepiece model (*.model, e.g. "
            "XLM-R's sentencepiece.bpe.model for RxR), or '' for BERT-uncased"
        )
    if not path.is_file():
        raise DataError(
            f"data.vocab={spec!r}: no such file; give the path of a BERT vocab.txt "
            "or a sentencepiece .model, or '' for the packaged BERT-uncased vocab"
        )
    return path


def tokenizer_fingerprint(cfg) -> dict[str, str]:
    """What identifies a config's tokenizer: its kind, file name and the file's sha256 (the
    map builder puts it in its config hash, so maps built with another vocabulary are stale)."""
    path = tokenizer_file(cfg)
    return dict(
        kind="sentencepiece" if path.suffix == ".model" else "wordpiece",
        file=path.name,
        sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
    )


def tokenizer_from_config(cfg) -> BertTokenizer | SentencePieceTokenizer:
    """The instruction tokenizer of a config (``data.vocab``; see :func:`tokenizer_file`).

    ``''`` loads the packaged BERT-uncased vocabulary, ``*.txt`` a BERT vocab.txt, ``*.model``
    a sentencepiece model with XLM-R ids (RxR). The tokenizer must fit the model's text side.

    Raises:
      DataError: a missing or unknown file (see :func:`tokenizer_file`).
      ConfigError: the tokenizer has more ids than ``model.vocab_size`` or another pad id than
        ``model.pad_token_id``.
    """
    path = tokenizer_file(cfg)
    tok = SentencePieceTokenizer(path) if path.suffix == ".model" else BertTokenizer(path)
    m = cfg.model
    problems = []
    if tok.vocab_size > int(m.vocab_size):
        problems.append(f"{tok.vocab_size} ids but model.vocab_size={m.vocab_size}")
    if tok.pad_id != int(m.pad_token_id):
        problems.append(f"pad id {tok.pad_id} but model.pad_token_id={m.pad_token_id}")
    if problems:
        raise ConfigError(
            f"the tokenizer of data.vocab={str(cfg.data.vocab)!r} ({path}) has "
            f"{' and '.join(problems)}; set data.vocab to the model's vocabulary "
            "(RxR: XLM-R's sentencepiece.bpe.model) or change the model group"
        )
    return tok
