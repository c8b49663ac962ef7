"""Text metrics: hand-computed BLEU / ROUGE-L / EM@1, the tokeniser, and agreement with COCO."""

import math

import pytest

from vla3d_jax.eval import text

COCO_REASON = text.coco_unavailable_reason()
needs_coco = pytest.mark.skipif(COCO_REASON is not None, reason=f"COCO scorer: {COCO_REASON}")

CORPUS_PREDS = [
    "the robot picks up the red cup.",
    "open the drawer",
    "It's the cup's handle, isn't it?",
    "move left",
    "the cat sat on the mat",
    "",
    "put the knife on the board",
]
CORPUS_REFS = [
    ["The robot lifts the red cup.", "pick up the red cup"],
    "Open the top drawer.",
    ["it is the handle of the cup"],
    ["Move 0.5 m to the left; then stop.", "go left"],
    "the cat is on the mat",
    "nothing",
    ["place the knife onto the chopping board", "put knife on board"],
]


def test_bleu_matches_hand_computed_values():
    # 1-grams 5/6, 2-grams 3/5, 3-grams 1/4, 4-grams 0/3; equal lengths, so no brevity penalty.
    scores = text.bleu(["the cat sat on the mat"], ["the cat is on the mat"])
    assert scores["BLEU-1"] == pytest.approx(100 * 5 / 6)
    assert scores["BLEU-2"] == pytest.approx(100 * math.sqrt(5 / 6 * 3 / 5))
    assert scores["BLEU-3"] == pytest.approx(50.0)
    assert scores["BLEU-4"] == pytest.approx(0.0, abs=0.01)  # COCO smoothing: ~0, not 0/0


def test_bleu_brevity_penalty_and_closest_reference_length():
    short = text.bleu(["the cat"], ["the cat is on the mat"], max_n=2)
    assert short["BLEU-1"] == pytest.approx(100 * math.exp(1 - 6 / 2))
    assert short["BLEU-2"] == pytest.approx(100 * math.exp(1 - 6 / 2))
    # Hypothesis of 4 tokens, references of 3 and 6: the effective length is 3 (closest) -> BP 1.
    closest = text.bleu(["a b c d"], [["a b c", "a b c d e f"]], max_n=1)
    assert closest["BLEU-1"] == pytest.approx(100.0)
    # A tie (3 and 5 around 4) takes the shorter: still no penalty.
    tie = text.bleu(["a b c d"], [["a b c", "a b c d e"]], max_n=1)
    assert tie["BLEU-1"] == pytest.approx(100.0)
    # Corpus-level, not a mean of sentences: counts pool before the ratio.
    pooled = text.bleu(["a b", "c d e f"], ["a x", "c d e f"], max_n=1)
    assert pooled["BLEU-1"] == pytest.approx(100 * 5 / 6)


def test_bleu_clips_repeated_ngrams():
    scores = text.bleu(["the the the the"], ["the cat on the mat"], max_n=1)
    # 2 of 4 unigrams count (the reference holds "the" twice); brevity exp(1 - 5/4).
    assert scores["BLEU-1"] == pytest.approx(100 * 0.5 * math.exp(1 - 5 / 4))


def test_rouge_l_matches_hand_computed_values():
    assert text.rouge_l(["the cat sat on the mat"], ["the cat is on the mat"]) == pytest.approx(
        100 * 5 / 6
    )
    p, r, b2 = 1.0, 1 / 3, 1.2**2
    expected = 100 * (1 + b2) * p * r / (r + b2 * p)
    assert text.rouge_l(["the cat"], ["the cat is on the mat"]) == pytest.approx(expected)
    # Best precision and best recall are taken over references separately, then averaged.
    two = text.rouge_l(["the cat", "x y"], [["the cat is on the mat", "a cat"], "z"])
    p, r = 1.0, 0.5  # precision max(2/2, 1/2) = 1, recall max(2/6, 1/2) = 1/2
    assert two == pytest.approx(100 * (1 + b2) * p * r / (r + b2 * p) / 2)
    assert text.rouge_l([""], ["something"]) == 0.0


def test_exact_match_normalisation():
    preds = ["The red cup.", "a drawer", "cups", "Open it!", "the the"]
    refs = ["red cup", ["drawer", "box"], "cup", "open  it", "x"]
    assert text.normalize_answer("  The RED, cup!  ") == "red cup"
    assert text.normalize_answer("an apple and the theme") == "apple and theme"
    assert text.exact_match(preds, refs) == pytest.approx(100 * 3 / 5)


def test_coco_tokenize():
    assert text.coco_tokenize("Don't open the cup's lid, please!") == [
        "do",
        "n't",
        "open",
        "the",
        "cup",
        "'s",
        "lid",
        "please",
    ]
    assert text.coco_tokenize("Move 0.5 m (left) -- 1,000 e.g. x,y") == [
        "move",
        "0.5",
        "m",
        "-lrb-",
        "left",
        "-rrb-",
        "1,000",
        "e.g.",
        "x",
        "y",
    ]
    assert text.coco_tokenize("<obj> cup </obj><loc3>") == ["<obj>", "cup", "</obj>", "<loc3>"]


def test_bad_inputs_name_the_sample():
    with pytest.raises(ValueError, match="one entry per sample"):
        text.bleu(["a"], ["a", "b"])
    with pytest.raises(ValueError, match=r"references\[1\]"):
        text.caption_metrics(["a", "b"], ["a", ""], backend="python")
    with pytest.raises(ValueError, match=r"references\[0\] has a reference with no tokens"):
        text.rouge_l(["a"], ["..."])
    with pytest.raises(TypeError, match=r"predictions\[0\]"):
        text.exact_match([3], ["a"])
    with pytest.raises(ValueError, match="backend"):
        text.caption_metrics(["a"], ["a"], backend="nltk")


def test_python_backend_reports_meteor_unavailable():
    result = text.caption_metrics(CORPUS_PREDS, CORPUS_REFS, backend="python")
    assert set(result.scores) == {*text.BLEU_NAMES, "ROUGE-L", "EM@1"}
    assert "METEOR" in result.unavailable and "METEOR" not in result.scores
    with pytest.raises(KeyError, match="METEOR was not computed"):
        result["METEOR"]
    assert result.backend == "python" and result.num_samples == len(CORPUS_PREDS)
    assert result["EM@1"] == pytest.approx(100 / 7)  # "put the knife on the board" (articles)


def test_missing_java_or_package_gives_reasons_not_numbers(monkeypatch):
    real_find_spec = text.importlib.util.find_spec
    # Whether or not the [eval] extra is installed here: pretend it is, with no Java.
    monkeypatch.setattr(
        text.importlib.util,
        "find_spec",
        lambda name: object() if name == "pycocoevalcap" else real_find_spec(name),
    )
    monkeypatch.setattr(text.shutil, "which", lambda name: None)
    result = text.coco_caption_scores(["a cup"], ["a cup"])
    assert result.scores == {} and set(result.unavailable) == set(text.COCO_NAMES)
    assert all("Java" in why for why in result.unavailable.values())
    auto = text.caption_metrics(["a cup"], ["a cup"])
    assert auto.backend == "python" and "Java" in auto.unavailable["METEOR"]
    assert auto["BLEU-1"] == pytest.approx(100.0)

    monkeypatch.setattr(
        text.importlib.util,
        "find_spec",
        lambda name: None if name == "pycocoevalcap" else real_find_spec(name),
    )
    reason = text.coco_caption_scores(["a"], ["a"]).unavailable["METEOR"]
    assert "pycocoevalcap is not installed" in reason


@pytest.fixture(scope="module")
def coco_result():
    return text.caption_metrics(CORPUS_PREDS, CORPUS_REFS, backend="coco")


@needs_coco
def test_coco_tokenizer_agrees_with_ptb():
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    sentences = [
        *CORPUS_PREDS,
        *(r for rs in CORPUS_REFS for r in ([rs] if isinstance(rs, str) else rs)),
    ]
    sentences += ["I'm here, they've gone -- we'll see...", "[the box] {x} 50% $5", "Mr. Smith's."]
    ptb = PTBTokenizer().tokenize({i: [{"caption": s}] for i, s in enumerate(sentences)})
    for i, s in enumerate(sentences):
        assert " ".join(text.coco_tokenize(s)) == ptb[i][0], s


@needs_coco
def test_python_backend_matches_coco_scorer(coco_result):
    python = text.caption_metrics(CORPUS_PREDS, CORPUS_REFS, backend="python")
    assert coco_result.backend == "coco" and not coco_result.unavailable
    for name in (*text.BLEU_NAMES, "ROUGE-L", "EM@1"):
        assert python[name] == pytest.approx(coco_result[name], abs=1e-6), name
    assert 0.0 < coco_result["METEOR"] < 100.0


@needs_coco
def test_coco_tokenizer_failure_is_reported(monkeypatch):
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    def fail(self, captions):
        raise PermissionError("read-only package directory")

    monkeypatch.setattr(PTBTokenizer, "tokenize", fail)
    result = text.coco_caption_scores(["a cup"], ["a cup"])
    assert result.scores == {}
    assert all("read-only" in why for why in result.unavailable.values())
