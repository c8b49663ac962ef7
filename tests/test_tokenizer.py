"""Tokenizer: deterministic training, atomic special tokens, batching, save/load, extension."""

import io
import json
import logging
import pickle
import random

import numpy as np
import pytest
import sentencepiece as spm

from vla3d_jax.tokenizer import (
    META_FILE,
    MODEL_FILE,
    Tokenizer,
    TokenizerConfig,
    extend_tokenizer,
    t5_sentinels,
    train_tokenizer,
)
from vla3d_jax.tokens import special_tokens, token_ids

SPECIALS = special_tokens()
WORDS = "pick up the red blue green cup block drawer open close slide door push button".split()
VOCAB = 1200  # 779 specials + 3 meta pieces + ~418 learned


def make_corpus(n_lines: int = 500, with_specials: bool = True, seed: int = 0) -> list[str]:
    """Real words plus pseudo-words (enough distinct substrings for a 1200-piece unigram vocab)."""
    rng = random.Random(seed)
    syllables = "ka to ri mu se na lo pe di gu ba fe zo ha ji wu".split()
    pseudo = ["".join(rng.choices(syllables, k=rng.randint(1, 4))) for _ in range(1000)]
    lines = []
    for i in range(n_lines):
        words = rng.choices(WORDS, k=4) + rng.choices(pseudo, k=rng.randint(2, 8))
        rng.shuffle(words)
        line = " ".join(words)
        if with_specials and i % 3 == 0:
            line = f"<scene> </scene> {line} <obj> the cup </obj><loc{i % 256}><loc{i * 7 % 256}>"
        lines.append(line)
    return lines


@pytest.fixture(scope="module")
def tok() -> Tokenizer:
    return train_tokenizer(make_corpus(), None, VOCAB)


def test_training_is_deterministic(tok):
    again = train_tokenizer(iter(make_corpus()), None, VOCAB)
    assert again.to_bytes() == tok.to_bytes()
    other = train_tokenizer(make_corpus(seed=1), None, VOCAB)
    assert other.to_bytes() != tok.to_bytes()


def test_t5_conventions_and_special_ids(tok):
    assert tok.vocab_size == VOCAB
    assert (tok.pad_id, tok.eos_id, tok.unk_id) == (0, 1, 2)
    assert [tok.id_to_piece(i) for i in range(3)] == ["<pad>", "</s>", "<unk>"]
    ids = [tok.piece_to_id(t) for t in SPECIALS]
    assert ids == list(range(VOCAB - len(SPECIALS), VOCAB))  # contiguous, in order, last
    assert [tok.id_to_piece(i) for i in ids] == list(SPECIALS)
    assert tok.metadata["first_special_id"] == ids[0]
    assert tok.metadata["last_special_id"] == ids[-1]
    vocab = token_ids(tok.piece_to_id, tok.unk_id)  # what the decoders and parsers use
    assert vocab.loc.tolist() == ids[:256] and vocab.act_sep == VOCAB - 1
    with pytest.raises(KeyError, match="<loc256>"):
        tok.piece_to_id("<loc256>")


def test_train_with_t5_sentinels():
    tok = train_tokenizer(make_corpus(), None, VOCAB + 100, t5_extra_ids=100)
    base = VOCAB - len(SPECIALS)
    assert tok.piece_to_id("<extra_id_99>") == base
    assert tok.piece_to_id("<extra_id_0>") == base + 99
    assert tok.first_special_id == base + 100
    assert tok.encode("a<extra_id_3>b", add_eos=False).count(tok.piece_to_id("<extra_id_3>")) == 1


def test_every_special_token_is_one_id_anywhere(tok):
    for token in SPECIALS:
        i = tok.piece_to_id(token)
        for text in (token, f"cup{token}", f"cup {token} door", f"{token}cup", f"up{token}{token}"):
            ids = tok.encode(text, add_eos=False)
            assert ids.count(i) == text.count(token), (text, ids)
            others = [j for j in ids if j != i]
            assert all(j < tok.first_special_id for j in others), (text, ids)
            assert token not in "".join(tok.id_to_piece(j) for j in others)


def test_a_leading_special_token_is_the_first_id(tok):
    """No dummy-prefix piece before a leading special token (as HF's T5 tokenizer): a model that
    must write a box or actions from its first decoding position can reproduce the reference."""
    ids = tok.encode("<aloc3><arot1> cup", add_eos=False)
    assert ids[:2] == [tok.piece_to_id("<aloc3>"), tok.piece_to_id("<arot1>")]
    batch, _ = tok.encode_batch(["<loc1> cup", "cup <loc1>"], max_len=8)
    assert batch[0, 0] == tok.piece_to_id("<loc1>")
    assert tok.decode(batch[0]) == "<loc1> cup" and tok.decode(batch[1]) == "cup <loc1>"
    assert not tok.is_special(batch[1, 0]) and tok.is_special(batch[0, 0])


def test_round_trip_keeps_special_tokens(tok):
    texts = [
        "pick up <obj> the red cup </obj><loc1><loc2><loc3><loc4><loc5><loc255>",
        "<scene></scene> open the drawer <image> slide the door </image>",
        "push<pcd>button</pcd> <aloc0><aloc7><aloc9><arot1><arot2><arot255><gripper1><ACT_SEP>",
        "cup<loc3>",
        "<ACT_SEP>",
        "",
    ]
    for text in texts:
        assert tok.decode(tok.encode(text)) == text
    # What normalisation does: whitespace runs collapse, the ends are stripped.
    assert tok.decode(tok.encode("  open\tthe \n door  <loc3> ")) == "open the door <loc3>"


def test_decode_stops_at_eos_and_drops_pad(tok):
    ids = tok.encode("open <loc9> door") + tok.encode("blue cup")
    assert tok.decode([tok.pad_id] + ids + [tok.pad_id] * 3) == "open <loc9> door"
    assert tok.decode(np.array(tok.encode("cup", add_eos=False) + [0, 0], np.int32)) == "cup"
    assert tok.decode_batch(np.array([ids, ids[::-1]])) == [tok.decode(ids), tok.decode(ids[::-1])]
    with pytest.raises(ValueError, match="out of range"):
        tok.decode([VOCAB])


def test_encode_batch_pads_and_masks(tok):
    texts = ["pick up the cup", "<obj> door </obj><loc1><loc2>", ""]
    ids, mask = tok.encode_batch(texts, max_len=16)
    assert ids.shape == mask.shape == (3, 16)
    assert ids.dtype == np.int32 and mask.dtype == np.bool_
    for row, m, text in zip(ids, mask, texts, strict=True):
        ref = tok.encode(text)
        assert m.sum() == len(ref) and m[: len(ref)].all()
        assert row[: len(ref)].tolist() == ref and (row[len(ref) :] == tok.pad_id).all()
    assert tok.decode_batch(ids) == texts
    no_eos, _ = tok.encode_batch(texts, max_len=16, add_eos=False)
    assert tok.eos_id not in no_eos


def test_encode_batch_truncation(tok, caplog):
    texts = ["cup", "pick up the red cup and open the drawer <loc1><loc2><loc3><loc4>"]
    n = len(tok.encode(texts[1]))
    with pytest.raises(ValueError, match=f"sample 1 has {n} tokens > max_len=6"):
        tok.encode_batch(texts, max_len=6)
    with caplog.at_level(logging.WARNING, logger="vla3d_jax.tokenizer"):
        ids, mask = tok.encode_batch(texts, max_len=6, truncation="truncate")
    assert "truncated 1 of 2" in caplog.text
    assert ids[1].tolist() == tok.encode(texts[1])[:5] + [tok.eos_id] and mask[1].all()
    with pytest.raises(ValueError, match="truncation"):
        tok.encode_batch(texts, max_len=6, truncation="drop")


def test_save_load_round_trip(tok, tmp_path):
    tok.save(tmp_path)
    meta = json.loads((tmp_path / META_FILE).read_text())
    assert meta["vocab_size"] == VOCAB and meta["num_special_tokens"] == len(SPECIALS)
    loaded = Tokenizer.load(tmp_path)
    assert loaded.to_bytes() == tok.to_bytes() == (tmp_path / MODEL_FILE).read_bytes()
    assert loaded.encode("cup <loc3>") == tok.encode("cup <loc3>")
    assert pickle.loads(pickle.dumps(tok)).to_bytes() == tok.to_bytes()


def test_load_rejects_corrupt_files(tok, tmp_path):
    tok.save(tmp_path)
    data = bytearray((tmp_path / MODEL_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / MODEL_FILE).write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"spiece\.model has sha256 .* corrupt"):
        Tokenizer.load(tmp_path)
    tok.save(tmp_path)
    meta = json.loads((tmp_path / META_FILE).read_text())
    (tmp_path / META_FILE).write_text(json.dumps({**meta, "first_special_id": 5}))
    with pytest.raises(ValueError, match=r"tokenizer\.json disagrees .*first_special_id"):
        Tokenizer.load(tmp_path)
    (tmp_path / META_FILE).unlink()
    with pytest.raises(ValueError, match=r"tokenizer\.json"):
        Tokenizer.load(tmp_path)
    with pytest.raises(ValueError, match="not a valid SentencePiece model"):
        Tokenizer.from_bytes(b"not a model")


def test_training_input_errors():
    with pytest.raises(ValueError, match="vocab_size=700 leaves no room"):
        train_tokenizer(make_corpus(), None, 700)
    for empty in ([], ["", "  \n"]):
        with pytest.raises(ValueError, match="corpus is empty"):
            train_tokenizer(empty, None, VOCAB)
    with pytest.raises(ValueError, match="could not train a 5000-piece vocabulary"):
        train_tokenizer(make_corpus(), None, 5000)
    with pytest.raises(ValueError, match="num_threads"):
        train_tokenizer(make_corpus(), None, VOCAB, num_threads=4)


def _train_base(path, **kwargs) -> spm.SentencePieceProcessor:
    """A small T5-like spiece.model with no special tokens, standing in for FlanT5's."""
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(make_corpus(with_specials=False)),
        model_writer=buf,
        vocab_size=300,
        pad_id=0,
        eos_id=1,
        unk_id=2,
        bos_id=-1,
        num_threads=1,
        minloglevel=2,
        **kwargs,
    )
    path.write_bytes(buf.getvalue())
    return spm.SentencePieceProcessor(model_proto=buf.getvalue())


def test_extend_keeps_base_ids_and_matches_hf_layout(tmp_path):
    base = _train_base(tmp_path / "base.model")
    n = base.get_piece_size()
    tok = extend_tokenizer(tmp_path / "base.model", tmp_path / "out")
    assert tok.vocab_size == n + 100 + len(SPECIALS)
    assert [tok.id_to_piece(i) for i in range(n)] == [base.id_to_piece(i) for i in range(n)]
    assert [tok.piece_to_id(s) for s in t5_sentinels()] == list(range(n, n + 100))
    assert tok.piece_to_id("<extra_id_0>") == n + 99  # HF: <extra_id_0> is the last sentinel
    assert [tok.piece_to_id(t) for t in SPECIALS] == [n + 100 + i for i in range(len(SPECIALS))]
    text = "pick up the blue block"
    assert tok.encode(text) == base.encode(text, add_eos=True)
    assert tok.decode(tok.encode(f"{text}<loc7>")) == f"{text}<loc7>"
    assert Tokenizer.load(tmp_path / "out").to_bytes() == tok.to_bytes()
    # Extending the result again is a no-op, not a second copy of the tokens.
    again = extend_tokenizer(tmp_path / "out" / MODEL_FILE, None)
    assert again.to_bytes() == tok.to_bytes()
    plain = extend_tokenizer(tmp_path / "base.model", None, t5_extra_ids=0)
    assert plain.first_special_id == n


def test_extend_refuses_a_clashing_piece(tmp_path):
    _train_base(tmp_path / "base.model", user_defined_symbols=["<obj>"])
    with pytest.raises(ValueError, match=r"base\.model: already has '<obj>' as id 3"):
        extend_tokenizer(tmp_path / "base.model", None)
    (tmp_path / "junk.model").write_bytes(b"\xff\xfe junk")
    with pytest.raises(ValueError, match=r"junk\.model: not a SentencePiece model"):
        extend_tokenizer(tmp_path / "junk.model", None)


def test_every_vocabulary_keeps_printable_ascii():
    """Characters the corpus never shows still encode (so one dataset's tokenizer can spell
    another's text), unless the config asks for none."""
    corpus = ["pick up the red block", "open the drawer"] * 10
    unseen = "Azure? Quick: 7 jumps!"
    tok = TokenizerConfig(hard_vocab_limit=False).train(corpus, None)
    assert tok.unk_id not in tok.encode(unseen) and tok.decode(tok.encode(unseen)) == unseen
    bare = TokenizerConfig(hard_vocab_limit=False, required_chars="").train(corpus, None)
    assert bare.unk_id in bare.encode(unseen)
