"""SentencePiece tokenizer with the interaction tokens: trained on our corpus, or a user's own
`spiece.model` (e.g. FlanT5's) extended, and saved beside checkpoints as `spiece.model` +
`tokenizer.json`.

Vocabulary layout (both ways): learned/base pieces, then optionally T5's `<extra_id_N>`
sentinels in Hugging Face order (`<extra_id_99>` first, `<extra_id_0>` last), then the 779
`special_tokens()` in order, so the specials are always the last, contiguous ids. Extending
FlanT5's 32000-piece model with the 100 sentinels puts `<loc0>` at 32100, the id the public 3D-VLA
code gets from HF `T5Tokenizer.add_tokens` (base + 100 + i). That spiece.model already holds the
sentinels: load it in HF with `extra_ids=0`.

Every added piece is USER_DEFINED, so it is one id wherever it appears, with or without spaces
around it ("cup<loc3>" -> the pieces of "cup", then `<loc3>`). Text round-trips through
`encode`/`decode` up to SentencePiece's normalisation (NFKC; tabs and newlines become spaces, runs
of whitespace collapse to one space, leading/trailing whitespace is dropped) and characters missing
from the vocabulary (decoded as " ⁇ "). A space before a special token costs one extra "▁" id;
glue specials to the preceding word where that matters. A text that starts with a special token
gets no dummy-prefix "▁" (as in Hugging Face's T5 tokenizer).
"""

import dataclasses
import hashlib
import io
import itertools
import json
import logging
import os
import string
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import sentencepiece as spm
from google.protobuf.message import DecodeError
from sentencepiece import sentencepiece_model_pb2 as sp_pb2

from vla3d_jax.tokens import special_tokens

MODEL_FILE, META_FILE = "spiece.model", "tokenizer.json"
_USER_DEFINED = sp_pb2.ModelProto.SentencePiece.USER_DEFINED
_TYPE_NAMES = {v: k for k, v in sp_pb2.ModelProto.SentencePiece.Type.items()}
# Trainer options that fix determinism and the T5 layout; callers may not override them.
_FIXED = frozenset(
    "model_type vocab_size pad_id eos_id unk_id bos_id num_threads input_sentence_size "
    "shuffle_input_sentence user_defined_symbols control_symbols".split()
)
log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class TokenizerConfig:
    vocab_size: int = 1200  # total pieces, the 779 special tokens and sentinels included
    t5_extra_ids: int = 0  # T5 `<extra_id_N>` sentinels; 100 to mirror FlanT5's layout
    # False lets a corpus too small for vocab_size give fewer pieces; models read the real size
    # from Tokenizer.vocab_size, never from this config.
    hard_vocab_limit: bool = True
    # Characters every vocabulary keeps as pieces, seen in the corpus or not (printable ASCII),
    # so that the tokenizer of one sim suite's dataset also spells the other's text
    # (`generate_data --tokenizer-from`) instead of mapping a character it never saw to unk.
    required_chars: str = string.ascii_letters + string.digits + string.punctuation

    def __post_init__(self):
        floor = len(special_tokens()) + self.t5_extra_ids + 3  # + pad, eos, unk
        if self.vocab_size <= floor:
            raise ValueError(
                f"TokenizerConfig.vocab_size={self.vocab_size} leaves no room for learned pieces "
                f"beside {floor} fixed ones (special tokens, sentinels, pad/eos/unk)"
            )
        if self.t5_extra_ids < 0:
            raise ValueError(f"TokenizerConfig.t5_extra_ids must be >= 0, got {self.t5_extra_ids}")

    def train(self, corpus: Iterable[str], out_dir: str | os.PathLike | None) -> "Tokenizer":
        """Train this tokenizer on `corpus` (see `train_tokenizer`)."""
        return train_tokenizer(
            corpus,
            out_dir,
            self.vocab_size,
            t5_extra_ids=self.t5_extra_ids,
            hard_vocab_limit=self.hard_vocab_limit,
            required_chars=self.required_chars,
        )


def t5_sentinels(n: int = 100) -> list[str]:
    """HF T5Tokenizer's sentinel order: `<extra_id_{n-1}>` first, `<extra_id_0>` last."""
    return [f"<extra_id_{i}>" for i in reversed(range(n))]


def _append_user_defined(proto: sp_pb2.ModelProto, pieces: Sequence[str], source: str) -> None:
    existing = {p.piece: (i, p.type) for i, p in enumerate(proto.pieces)}
    for piece in pieces:
        if piece in existing:
            i, kind = existing[piece]
            raise ValueError(
                f"{source}: already has {piece!r} as id {i} ({_TYPE_NAMES[kind]}); appending it "
                "again would shift every later special id, so refusing to extend this model"
            )
        proto.pieces.add(piece=piece, score=0.0, type=_USER_DEFINED)


def _checked_corpus(corpus: Iterable[str]) -> Iterator[str]:
    """Fail on an empty corpus before sentencepiece does (its error does not say so)."""
    it = iter(corpus)
    for k, line in enumerate(it):
        if not isinstance(line, str):
            raise TypeError(f"corpus item {k} is {type(line).__name__}, expected str")
        if line.strip():
            return itertools.chain([line], it)
    raise ValueError("corpus is empty (no non-blank line): cannot train a tokenizer")


def train_tokenizer(
    corpus: Iterable[str],
    out_dir: str | os.PathLike | None,
    vocab_size: int,
    *,
    t5_extra_ids: int = 0,
    character_coverage: float = 1.0,
    seed: int = 0,
    **trainer_kwargs: Any,
) -> "Tokenizer":
    """Train a unigram SentencePiece model on `corpus` (one sentence per item), T5-style.

    pad=0, eos=1, unk=2, no bos. `vocab_size` counts everything, the special tokens and
    `t5_extra_ids` sentinels included. Deterministic: one thread, every sentence used in order,
    fixed seed, so the same corpus and settings give the same model bytes. `trainer_kwargs` go
    to `SentencePieceTrainer` (e.g. `normalization_rule_name`). Saves to `out_dir` unless None.
    """
    added = t5_sentinels(t5_extra_ids) + list(special_tokens())
    if vocab_size <= 3 + len(added):
        raise ValueError(
            f"vocab_size={vocab_size} leaves no room for learned pieces: pad/eos/unk + "
            f"{t5_extra_ids} sentinels + {len(special_tokens())} special tokens = {3 + len(added)}"
        )
    if fixed := sorted(set(trainer_kwargs) & _FIXED):
        raise ValueError(f"train_tokenizer sets {fixed} itself; do not pass them")
    sentences = _checked_corpus(corpus)
    spm.set_random_generator_seed(seed)  # process-global; only sampling paths use it
    buf = io.BytesIO()
    try:
        spm.SentencePieceTrainer.train(
            sentence_iterator=sentences,
            model_writer=buf,
            model_type="unigram",
            vocab_size=vocab_size,
            pad_id=0,
            eos_id=1,
            unk_id=2,
            bos_id=-1,
            user_defined_symbols=added,
            num_threads=1,
            input_sentence_size=0,  # 0: every sentence, no sampling
            shuffle_input_sentence=False,
            character_coverage=character_coverage,
            minloglevel=trainer_kwargs.pop("minloglevel", 2),  # quiet unless asked
            **trainer_kwargs,
        )
    except RuntimeError as err:
        raise ValueError(
            f"sentencepiece could not train a {vocab_size}-piece vocabulary from this corpus "
            f"(a small corpus supports only a small vocab_size): {err}"
        ) from err
    # The trainer puts user-defined symbols right after pad/eos/unk; move them to the end so
    # a trained and an extended model share one layout (specials last, as after HF add_tokens).
    proto = sp_pb2.ModelProto.FromString(buf.getvalue())
    learned = [p for p in proto.pieces if p.type != _USER_DEFINED]
    del proto.pieces[:]
    proto.pieces.extend(learned)
    _append_user_defined(proto, added, "trained model")
    tok = Tokenizer.from_bytes(proto.SerializeToString())
    if out_dir is not None:
        tok.save(out_dir)
    return tok


def extend_tokenizer(
    spiece_model_path: str | os.PathLike, out_dir: str | os.PathLike | None, t5_extra_ids: int = 100
) -> "Tokenizer":
    """Append `t5_extra_ids` HF-ordered sentinels, then the special tokens, to a `spiece.model`.

    Base pieces keep their ids. With FlanT5's model and the default 100 sentinels, special token
    i gets id 32100 + i, as in the public 3D-VLA code. A model already extended this way is
    returned unchanged; any other clash with an existing piece raises ValueError.
    """
    path = Path(spiece_model_path)
    try:
        proto = sp_pb2.ModelProto.FromString(path.read_bytes())
    except DecodeError as err:
        raise ValueError(f"{path}: not a SentencePiece model: {err}") from err
    added = t5_sentinels(t5_extra_ids) + list(special_tokens())
    tail = [(p.piece, p.type) for p in proto.pieces[max(0, len(proto.pieces) - len(added)) :]]
    if tail != [(a, _USER_DEFINED) for a in added]:
        _append_user_defined(proto, added, str(path))
    try:
        tok = Tokenizer.from_bytes(proto.SerializeToString())
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err
    if out_dir is not None:
        tok.save(out_dir)
    return tok


class Tokenizer:
    """A SentencePiece processor plus the checks and batching the pipeline needs.

    Built from serialized model bytes; refuses a model whose special tokens are not single,
    contiguous, in-order ids that survive encoding glued together, or that lacks pad or eos.
    Pickles as its model bytes (Grain workers).
    """

    def __init__(self, model_bytes: bytes):
        self._bytes = bytes(model_bytes)
        self._sp = spm.SentencePieceProcessor()
        try:
            self._sp.LoadFromSerializedProto(self._bytes)
        except RuntimeError as err:
            raise ValueError(f"not a valid SentencePiece model: {err}") from err
        if self.pad_id < 0 or self.eos_id < 0:
            raise ValueError(f"model needs pad and eos pieces, has {self.pad_id=}, {self.eos_id=}")
        specials = special_tokens()
        first = self._sp.piece_to_id(specials[0])
        for k, token in enumerate(specials):
            if (i := self._sp.piece_to_id(token)) != first + k or i == self.unk_id:
                raise ValueError(
                    f"special token {token!r} has id {i}, expected {first + k}: the special "
                    "tokens must be contiguous pieces in special_tokens() order"
                )
        # Atomic in practice, not only in the table: a normalizer that rewrites "<", or a piece
        # that is not USER_DEFINED, would split them inside text. One leading piece may be the
        # dummy-prefix "▁".
        ids = list(range(first, first + len(specials)))
        glued = self._sp.encode("".join(specials))
        if glued[-len(ids) :] != ids or len(glued) > len(ids) + 1:
            raise ValueError("special tokens do not encode to single ids inside text")
        self.first_special_id, self.num_special_tokens = first, len(specials)
        self._prefix_id = glued[0] if len(glued) == len(ids) + 1 else None

    def _strip_prefix(self, row: list[int]) -> list[int]:
        """Drop the dummy-prefix "▁" SentencePiece puts before a text that starts with a special
        token, as Hugging Face's T5 tokenizer does (added tokens are split off before
        SentencePiece runs). A model then writes a box or actions from its first position."""
        if len(row) > 1 and row[0] == self._prefix_id and self.is_special(row[1]):
            return row[1:]
        return row

    def is_special(self, i: int) -> bool:
        return self.first_special_id <= int(i) < self.first_special_id + self.num_special_tokens

    @classmethod
    def from_bytes(cls, model_bytes: bytes) -> "Tokenizer":
        """From a serialized ModelProto (e.g. an Orbax assets item)."""
        return cls(model_bytes)

    def to_bytes(self) -> bytes:
        return self._bytes

    def __reduce__(self):
        return (Tokenizer.from_bytes, (self._bytes,))

    @property
    def vocab_size(self) -> int:
        return self._sp.get_piece_size()

    @property
    def pad_id(self) -> int:
        return self._sp.pad_id()

    @property
    def eos_id(self) -> int:
        return self._sp.eos_id()

    @property
    def unk_id(self) -> int:
        return self._sp.unk_id()

    def piece_to_id(self, piece: str) -> int:
        """Id of a piece; KeyError for one not in the vocabulary (instead of silently unk)."""
        i = self._sp.piece_to_id(piece)
        if i == self.unk_id and piece != self._sp.id_to_piece(i):
            raise KeyError(f"{piece!r} is not a piece of this vocabulary")
        return i

    def id_to_piece(self, i: int) -> str:
        self._check_ids([i])
        return self._sp.id_to_piece(int(i))

    def encode(self, text: str, add_eos: bool = True) -> list[int]:
        return self._strip_prefix(self._sp.encode(text, add_eos=add_eos))

    def encode_batch(
        self,
        texts: Sequence[str],
        max_len: int,
        add_eos: bool = True,
        truncation: Literal["error", "truncate"] = "error",
    ) -> tuple[np.ndarray, np.ndarray]:
        """texts: B strings -> (ids [B, max_len] int32 right-padded with pad_id, mask [B, max_len]
        bool, True on real tokens). A text longer than `max_len` raises ValueError naming it, or
        with truncation="truncate" is cut (keeping the final eos, as HF does) and logged."""
        if truncation not in ("error", "truncate"):
            raise ValueError(f"truncation must be 'error' or 'truncate', got {truncation!r}")
        if max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        rows = [self._strip_prefix(r) for r in self._sp.encode(list(texts), add_eos=add_eos)]
        long = [(k, len(r)) for k, r in enumerate(rows) if len(r) > max_len]
        if long and truncation == "error":
            k, n = long[0]
            raise ValueError(
                f"sample {k} has {n} tokens > max_len={max_len} ({len(long)} of {len(rows)} "
                "samples too long); raise max_len or pass truncation='truncate'"
            )
        if long:
            log.warning(
                f"truncated {len(long)} of {len(rows)} samples to max_len={max_len} (longest "
                f"{max(n for _, n in long)} tokens); indices {[k for k, _ in long]}"
            )
        ids = np.full((len(rows), max_len), self.pad_id, np.int32)
        mask = np.zeros((len(rows), max_len), bool)
        for k, r in enumerate(rows):
            if len(r) > max_len:
                r = r[: max_len - 1] + [self.eos_id] if add_eos else r[:max_len]
            ids[k, : len(r)], mask[k, : len(r)] = r, True
        return ids, mask

    def _check_ids(self, ids: Sequence[int]) -> None:
        bad = [int(i) for i in ids if not 0 <= int(i) < self.vocab_size]
        if bad:
            raise ValueError(f"token ids {bad[:5]} out of range [0, {self.vocab_size})")

    def decode(self, ids: Sequence[int] | np.ndarray) -> str:
        """ids [L] -> text: stops at the first eos, drops pad, keeps special tokens verbatim."""
        ids = np.asarray(ids, np.int64).reshape(-1).tolist()
        if self.eos_id in ids:
            ids = ids[: ids.index(self.eos_id)]
        ids = [i for i in ids if i != self.pad_id]
        self._check_ids(ids)
        return self._sp.decode(ids)

    def decode_batch(self, ids: Sequence[Sequence[int]] | np.ndarray) -> list[str]:
        """ids [B, L] -> B texts, each as `decode`."""
        return [self.decode(row) for row in ids]

    @property
    def metadata(self) -> dict[str, Any]:
        """What `tokenizer.json` holds; also suits an Orbax assets item."""
        return {
            "vocab_size": self.vocab_size,
            "num_special_tokens": self.num_special_tokens,
            "first_special_id": self.first_special_id,
            "last_special_id": self.first_special_id + self.num_special_tokens - 1,
            "sha256": hashlib.sha256(self._bytes).hexdigest(),
        }

    def save(self, directory: str | os.PathLike) -> Path:
        """Write `spiece.model` and `tokenizer.json` into `directory` (created); return it."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        (directory / MODEL_FILE).write_bytes(self._bytes)
        (directory / META_FILE).write_text(json.dumps(self.metadata, indent=2) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike) -> "Tokenizer":
        """Read what `save` wrote; verify the hash and the special-token layout."""
        model_path, meta_path = Path(directory) / MODEL_FILE, Path(directory) / META_FILE
        try:
            meta = json.loads(meta_path.read_text())
            data = model_path.read_bytes()
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"cannot read tokenizer from {directory}: {err}") from err
        digest = hashlib.sha256(data).hexdigest()
        if not isinstance(meta, dict) or meta.get("sha256") != digest:
            recorded = meta.get("sha256") if isinstance(meta, dict) else None
            raise ValueError(
                f"{model_path} has sha256 {digest}, but {meta_path} records {recorded}: "
                "the model file is corrupt or was replaced"
            )
        try:
            tok = cls(data)
        except ValueError as err:
            raise ValueError(f"{model_path}: {err}") from err
        actual = tok.metadata
        if diff := {k: (v, actual.get(k)) for k, v in meta.items() if actual.get(k) != v}:
            raise ValueError(f"{meta_path} disagrees with {model_path} (recorded, actual): {diff}")
        return tok
