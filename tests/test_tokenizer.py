"""Tokenizers: BERT-uncased WordPiece ids checked against vocab.txt line numbers, truncation,
bad vocabularies, and the XLM-R id convention of the sentencepiece tokenizer."""

from __future__ import annotations

from importlib import resources

import pytest

from bevbert_jax.errors import DataError
from bevbert_jax.world.instructions import BertTokenizer, SentencePieceTokenizer
from bevbert_jax.world.tokenizers import load_tokenizer, truncate


@pytest.fixture(scope="module")
def bert():
    return BertTokenizer()


@pytest.fixture(scope="module")
def vocab_lines():
    text = resources.files("bevbert_jax").joinpath("assets/bert_uncased_vocab.txt").read_text()
    return text.splitlines()


def _line_id(lines, token):
    """Id of ``token`` = its 0-based line number in vocab.txt (independent of the tokenizer)."""
    return lines.index(token)


def test_hand_checked_ids(bert, vocab_lines):
    # Line numbers read with `grep -n -x`: walk 3329, past 2628, the 1997, sofa 10683.
    assert bert.encode("walk past the sofa") == [101, 3328, 2627, 1996, 10682, 102]
    # Uppercase, punctuation and a word that WordPiece splits (counter + ##top).
    pieces = ["[CLS]", "walk", "past", "the", "sofa", "to", "the", "counter", "##top", ".", "[SEP]"]
    expect = [_line_id(vocab_lines, p) for p in pieces]
    assert bert.encode("Walk past the SOFA to the countertop.") == expect
    assert bert.tokenize("Walk past the SOFA to the countertop.") == pieces[1:-1]
    assert bert.decode(expect) == "walk past the sofa to the countertop."
    # Accents are stripped by the uncased tokenizer.
    assert bert.encode("Café") == [101, _line_id(vocab_lines, "cafe"), 102]


def test_special_ids_and_size(bert, vocab_lines):
    assert (bert.pad_id, bert.unk_id, bert.cls_id, bert.sep_id, bert.mask_id) == (
        0,
        100,
        101,
        102,
        103,
    )
    assert bert.vocab_size == len(vocab_lines) == 30522
    assert bert.encode("") == [101, 102]


def test_truncation_keeps_sep_last(bert):
    full = bert.encode("walk past the sofa")
    assert bert.encode("walk past the sofa", max_len=4) == [101, 3328, 2627, 102]
    assert bert.encode("walk past the sofa", max_len=6) == full
    assert bert.encode("walk past the sofa", max_len=100) == full
    assert truncate([1, 2, 3, 4, 5], 3) == [1, 2, 5]
    assert truncate([1, 2], None) == [1, 2]
    with pytest.raises(ValueError):
        truncate([1, 2, 3], 1)


def test_encode_batch_matches_encode(bert):
    texts = ["walk past the sofa", "Turn LEFT at the stairs.", "", "go " * 100]
    assert bert.encode_batch(texts, max_len=12) == [bert.encode(t, 12) for t in texts]
    assert all(len(e) <= 12 and e[-1] == 102 for e in bert.encode_batch(texts, 12))


def test_bert_rules_for_odd_text(bert, vocab_lines):
    # BERT's basic tokenizer and WordPiece, by the rules of its tokenization.py (not by any
    # version of `tokenizers`, whose 1.x defaults differ): a word of more than 100 characters
    # is one [UNK]; special tokens written in the text stay whole; CJK characters are words of
    # their own; control characters vanish and zero-width ones split nothing; punctuation is
    # split off character by character.
    assert bert.tokenize("x" * 101) == ["[UNK]"]
    assert bert.tokenize("x" * 100)[0] == "xx"
    assert len(bert.tokenize("x" * 100)) > 1
    assert bert.tokenize("go [MASK] left") == ["go", "[MASK]", "left"]
    assert bert.encode("go [MASK]")[2] == 103
    assert bert.tokenize("\u53a8 stop")[1:] == ["stop"]
    assert len(bert.tokenize("\u53a8\u623f stop")) == 3
    assert bert.tokenize("a\x00b\tc") == ["ab", "c"]
    assert bert.tokenize("don't!!") == ["don", "'", "t", "!", "!"]
    assert bert.decode(bert.encode("go [MASK] left")) == "go left"


def test_custom_vocab_ids_follow_lines(tmp_path):
    vocab = tmp_path / "vocab.txt"
    vocab.write_text(
        "\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "walk", "##ing", "the"]) + "\n"
    )
    tok = BertTokenizer(vocab)
    assert (tok.pad_id, tok.unk_id, tok.cls_id, tok.sep_id, tok.mask_id) == (0, 1, 2, 3, 4)
    assert tok.vocab_size == 8
    assert tok.encode("Walking the dog") == [2, 5, 6, 7, 1, 3]


def test_bad_vocab_names_the_file(tmp_path):
    vocab = tmp_path / "my_vocab.txt"
    vocab.write_text("[PAD]\n[UNK]\n[SEP]\n[MASK]\nwalk\n")
    with pytest.raises(DataError, match=r"my_vocab\.txt lacks \[CLS\]"):
        BertTokenizer(vocab)
    with pytest.raises(DataError, match="nope.txt does not exist"):
        BertTokenizer(tmp_path / "nope.txt")


def test_load_tokenizer_specs(tmp_path):
    assert isinstance(load_tokenizer(""), BertTokenizer)
    assert load_tokenizer(None).cls_id == 101
    with pytest.raises(DataError, match="x.model does not exist"):
        load_tokenizer(tmp_path / "x.model")


# ---- sentencepiece ---------------------------------------------------------------------------

_CORPUS = (
    """walk past the sofa and turn left
go up the stairs and stop at the top
turn right at the kitchen and wait by the table
walk down the hallway past the bedroom door
exit the bathroom and go straight to the living room
stop next to the plant near the window
"""
    * 20
)


@pytest.fixture(scope="module")
def spm_model(tmp_path_factory):
    spm = pytest.importorskip("sentencepiece")
    d = tmp_path_factory.mktemp("spm")
    corpus = d / "corpus.txt"
    corpus.write_text(_CORPUS)
    spm.SentencePieceTrainer.train(
        input=str(corpus),
        model_prefix=str(d / "tiny"),
        vocab_size=48,
        model_type="unigram",
        character_coverage=1.0,
        minloglevel=2,
    )
    return d / "tiny.model"


def test_sentencepiece_xlmr_ids(spm_model):
    import sentencepiece as spm

    sp = spm.SentencePieceProcessor(model_file=str(spm_model))
    # A default-trained model has <unk>=0, <s>=1, </s>=2 (as XLM-R's own model).
    assert (sp.unk_id(), sp.bos_id(), sp.eos_id()) == (0, 1, 2)
    tok = SentencePieceTokenizer(spm_model)
    assert (tok.cls_id, tok.pad_id, tok.sep_id, tok.unk_id) == (0, 1, 2, 3)
    n = sp.get_piece_size()
    assert tok.mask_id == n + 1 and tok.vocab_size == n + 2
    text = "walk past the sofa"
    pieces = sp.encode(text, out_type=str)
    assert tok.tokenize(text) == pieces
    ids = tok.encode(text)
    # fairseq offset: each piece id + 1, wrapped in <s> ... </s>
    assert ids == [0] + [sp.piece_to_id(p) + 1 for p in pieces] + [2]
    assert min(ids[1:-1]) >= 4  # 0..3 are the fairseq specials
    assert tok.decode(ids) == text
    # A character never seen in training maps to <unk> = 3.
    assert 3 in tok.encode("walk \u4e2d")
    assert tok.encode(text, max_len=3) == [0, ids[1], 2]
    assert tok.encode_batch([text, "stop"], 5) == [tok.encode(text, 5), tok.encode("stop", 5)]


def test_sentencepiece_raw_ids_and_errors(spm_model, tmp_path):
    import sentencepiece as spm

    sp = spm.SentencePieceProcessor(model_file=str(spm_model))
    with pytest.raises(DataError, match="lacks a bos, eos or pad piece"):
        SentencePieceTokenizer(spm_model, xlmr_ids=False)  # trained without a pad piece
    bad = tmp_path / "broken.model"
    bad.write_bytes(b"not a model")
    with pytest.raises(DataError, match="broken.model is not a sentencepiece model"):
        SentencePieceTokenizer(bad)
    assert sp.get_piece_size() == 48


def test_corpus_vocab_keeps_berts_pieces_with_new_ids(tmp_path):
    from bevbert_jax.pretrain.tasks import word_id_range
    from bevbert_jax.world.tokenizers import corpus_vocab

    texts = ["Walk past the bathtub, then stop.", "Stop at the bathtub."]
    vocab = corpus_vocab(texts)
    # BERT-uncased cuts "bathtub" into bath ##tub; the specials first, [PAD] = 0
    assert vocab == [
        "[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]",
        ",", ".",
        "##tub", "at", "bath", "past", "stop", "the", "then", "walk",
    ]  # fmt: skip
    path = tmp_path / "vocab.txt"
    path.write_text("\n".join(vocab) + "\n")
    tok = BertTokenizer(path)
    assert (tok.pad_id, tok.cls_id, tok.sep_id, tok.mask_id, tok.vocab_size) == (0, 2, 3, 4, 15)
    assert tok.encode(texts[1]) == [2, 11, 8, 12, 9, 7, 6, 3]
    assert tok.tokenize(texts[0]) == BertTokenizer().tokenize(texts[0])
    # MLM's random replacements: the word pieces after the one-character block
    assert word_id_range(tok) == (7, 15)


def test_corpus_vocab_of_a_data_root(tmp_path):
    from bevbert_jax.config import load as config_lib
    from bevbert_jax.world.tokenizers import tokenizer_file

    cfg = config_lib.load_config("synthetic", [f"data.root={tmp_path}"])
    assert str(cfg.data.vocab) == "corpus"
    with pytest.raises(DataError, match=r"vocab.txt, which does not exist: make-world writes"):
        tokenizer_file(cfg)
    (tmp_path / "vocab.txt").write_text("[PAD]\n[UNK]\n[CLS]\n[SEP]\n[MASK]\nwalk\n")
    assert tokenizer_file(cfg) == tmp_path / "vocab.txt"
