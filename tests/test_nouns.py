"""Object mentions for real recordings: vocabulary matching (spaCy is optional)."""

import pytest

from vla3d_jax.data.nouns import find_objects, vocabulary_mentions


def test_vocabulary_longest_first_with_articles_and_spans():
    text = "Put the red cup on a plate next to the cup"
    found = vocabulary_mentions(text, ["cup", "red cup", "plate"])
    assert [(o.name, o.span) for o in found] == [
        ("the red cup", (4, 15)),
        ("a plate", (19, 26)),
        ("the cup", (35, 42)),
    ]
    assert all(text[a:b] == o.name for o in found for a, b in [o.span])
    assert all(o.segment_id == -1 for o in found)


def test_word_boundaries_and_duplicates():
    assert vocabulary_mentions("the cupboard", ["cup"]) == []
    found = vocabulary_mentions("the cup and the cup", ["cup"])
    assert [o.span for o in found] == [(0, 7)]  # one ObjectRef per distinct name


def test_needs_a_model_or_a_vocabulary():
    with pytest.raises(ValueError, match="no object vocabulary"):
        find_objects("pick up the cup")
    found = find_objects("pick up the cup", ["cup"], spacy_model="not_an_installed_model")
    assert [o.name for o in found] == ["the cup"]
