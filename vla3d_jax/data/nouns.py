"""Object mentions in the instructions of real recordings (sim episodes carry ground truth).

    objects = find_objects("put the red cup on the plate", vocabulary=("red cup", "plate"))

With the optional `[nlp]` extra and a spaCy pipeline that has a parser (e.g. a user-installed
`en_core_web_sm`, named by `spacy_model`), noun chunks come from spaCy; otherwise (or when the
pipeline cannot be loaded) phrases of a known object vocabulary are matched, longest first, on
word boundaries. Either way each mention is an `ObjectRef` with its character span and no
segment id (real recordings have no segmentation).
"""

import functools
import re
from collections.abc import Sequence

from vla3d_jax.data.schema import ObjectRef

_ARTICLES = ("the ", "a ", "an ")


def _strip_article(text: str) -> str:
    low = text.lower()
    for a in _ARTICLES:
        if low.startswith(a):
            return text[len(a) :]
    return text


@functools.cache
def _spacy(model: str):
    """The spaCy pipeline `model`, or None when spaCy or the model is not installed."""
    try:
        import spacy

        nlp = spacy.load(model)
    except (ImportError, OSError):
        return None
    return nlp if nlp.has_pipe("parser") else None


def vocabulary_mentions(text: str, vocabulary: Sequence[str]) -> list[ObjectRef]:
    """Non-overlapping mentions of vocabulary phrases (longest first), with a leading article
    included in the span when present: "put the red cup" -> "the red cup" (chars 4..15)."""
    taken: list[tuple[int, int]] = []
    found: list[ObjectRef] = []
    for phrase in sorted({p.strip() for p in vocabulary if p.strip()}, key=len, reverse=True):
        pattern = re.compile(rf"\b(?:(?:the|a|an)\s+)?{re.escape(phrase)}\b", re.IGNORECASE)
        for m in pattern.finditer(text):
            a, b = m.span()
            if any(a < y and x < b for x, y in taken):
                continue
            taken.append((a, b))
            found.append(ObjectRef(text[a:b], -1, (a, b)))
    found.sort(key=lambda o: o.span)
    names: set[str] = set()
    unique = []
    for obj in found:  # the schema wants distinct names: keep each phrase's first mention
        if obj.name.lower() not in names:
            names.add(obj.name.lower())
            unique.append(obj)
    return unique


def find_objects(
    text: str, vocabulary: Sequence[str] = (), spacy_model: str | None = None
) -> list[ObjectRef]:
    """Object mentions of `text`: spaCy noun chunks if `spacy_model` loads, else vocabulary
    matches. Raises ValueError if neither a loadable model nor a vocabulary is given."""
    nlp = _spacy(spacy_model) if spacy_model else None
    if nlp is not None:
        out, names = [], set()
        for chunk in nlp(text).noun_chunks:
            a, b = chunk.start_char, chunk.end_char
            if _strip_article(text[a:b]).strip() and text[a:b].lower() not in names:
                names.add(text[a:b].lower())
                out.append(ObjectRef(text[a:b], -1, (a, b)))
        return out
    if not vocabulary:
        why = f"spaCy model {spacy_model!r} could not be loaded" if spacy_model else "no model"
        raise ValueError(
            f"find_objects: {why} and no object vocabulary given; install the [nlp] extra with a "
            "parser model, or pass the objects the recordings show"
        )
    return vocabulary_mentions(text, vocabulary)
