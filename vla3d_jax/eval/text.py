"""Text metrics for the reasoning tasks: BLEU-1..4, METEOR, ROUGE-L and EM@1, on 0-100.

Two backends, recorded in every result:

- "coco": the COCO caption scorer (`pycocoevalcap`, the `[eval]` extra): Stanford PTB tokenisation
  (Java), then its BLEU, METEOR (Java) and ROUGE-L. This is the convention the paper's table uses.
- "python": `coco_tokenize` (a pure-Python approximation of the PTB tokeniser with COCO's
  punctuation removal), then `bleu` and `rouge_l`, which reproduce the COCO scorer's formulas
  (corpus-level BLEU with the "closest" reference length and its smoothing constants; ROUGE-L
  with beta 1.2 from the best precision and best recall over references, averaged over samples).
  METEOR has no pure-Python implementation here and is reported as unavailable.

EM@1 is the share of samples whose top prediction equals some reference after `normalize_answer`
(lower-case; punctuation removed; the articles "a", "an", "the" removed; whitespace collapsed),
the SQuAD convention.

A metric that cannot be computed (missing package or Java) is listed in `TextScores.unavailable`
with the reason, and never given a number.
"""

import dataclasses
import importlib.util
import math
import re
import shutil
import string
import subprocess
from collections import Counter
from collections.abc import Mapping, Sequence

BLEU_NAMES = ("BLEU-1", "BLEU-2", "BLEU-3", "BLEU-4")
COCO_NAMES = (*BLEU_NAMES, "METEOR", "ROUGE-L")
ROUGE_BETA = 1.2  # COCO's ROUGE-L weighting of recall against precision

References = Sequence[str | Sequence[str]]


@dataclasses.dataclass(frozen=True)
class TextScores:
    """Scores on 0-100 by metric name; metrics that could not be computed map to the reason."""

    scores: Mapping[str, float]
    unavailable: Mapping[str, str]
    num_samples: int
    backend: str  # "coco" (pycocoevalcap + PTB tokeniser) or "python" (coco_tokenize, bleu, ...)

    def __getitem__(self, name: str) -> float:
        if name in self.unavailable:
            raise KeyError(f"{name} was not computed: {self.unavailable[name]}")
        if name not in self.scores:
            raise KeyError(f"no metric {name!r}; have {sorted(self.scores)}")
        return self.scores[name]


# --------------------------------------------------------------------------------- tokenisation

# Tokens COCO's PTBTokenizer wrapper drops. Bracket tokens are lower-cased by the tokeniser to
# "-lrb-" etc. before this (upper-case) list is applied, so COCO keeps them; so do we.
_COCO_PUNCTUATION = frozenset(
    ["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-"]
    + [".", "?", "!", ",", ":", "-", "--", "...", ";"]
)
_BRACKETS = {"(": "-lrb-", ")": "-rrb-", "[": "-lsb-", "]": "-rsb-", "{": "-lcb-", "}": "-rcb-"}
_SPECIAL_WORDS = {"cannot": ["can", "not"], "gonna": ["gon", "na"], "gotta": ["got", "ta"]}
_SPECIAL_WORDS |= {"wanna": ["wan", "na"], "gimme": ["gim", "me"], "lemme": ["lem", "me"]}
_ABBREVIATIONS = frozenset("mr mrs ms dr st vs etc jr sr prof inc ltd co".split())
_LEADING = "\"'`([{$#"
_TRAILING = "\"'`)]}.,;:!?%"
_CLITIC_RE = re.compile(r"^(.+?)(n't|'s|'m|'d|'ll|'re|'ve)$")
_ACRONYM_RE = re.compile(r"^([a-z]\.)+[a-z]$")  # "e.g", "u.s": their final period stays
_PIECE_RE = re.compile(r"<[^<>\s]+>|[^\s<]+|<")  # an interaction token, or a run of other text
_COMMA_RE = re.compile(r"(?<!\d),|,(?!\d)")  # a comma, unless inside a number like 1,000


def _split_core(core: str) -> list[str]:
    if core in _SPECIAL_WORDS:
        return list(_SPECIAL_WORDS[core])
    match = _CLITIC_RE.match(core)
    return [match.group(1), match.group(2)] if match else [core]


def _split_word(word: str) -> list[str]:
    """One whitespace-free piece -> PTB-like tokens (before punctuation removal)."""
    if word.startswith("<") and word.endswith(">"):
        return [word]  # an interaction token
    head, tail = [], []
    while word and word[0] in _LEADING:
        head.append(_BRACKETS.get(word[0], "''" if word[0] in "\"'`" else word[0]))
        word = word[1:]
    while word:
        if word.endswith("..."):
            tail.append("...")
            word = word[:-3]
        elif word[-1] == "." and (word[:-1] in _ABBREVIATIONS or _ACRONYM_RE.match(word[:-1])):
            break  # an abbreviation ("mr.", "e.g.", "u.s.") keeps its period
        elif word[-1] in _TRAILING:
            tail.append(_BRACKETS.get(word[-1], "''" if word[-1] in '"`' else word[-1]))
            word = word[:-1]
        else:
            break
    return head + (_split_core(word) if word else []) + tail[::-1]


def coco_tokenize(text: str) -> list[str]:
    """Lower-cased PTB-style tokens with COCO's punctuation tokens removed.

    Approximates the Stanford PTBTokenizer as pycocoevalcap runs it: clitics split ("don't" ->
    "do n't", "cup's" -> "cup 's"), punctuation split off words and dropped, brackets kept as
    "-lrb-" / "-rrb-" (as COCO does), "--" and "..." dropped, decimal numbers and "1,000" kept,
    abbreviations with inner periods ("e.g.", "u.s.") kept. Interaction tokens such as `<loc12>`
    stay whole. Known differences from PTB: a number glued to a unit ("3.5cm") is one token here,
    and PTB's sentence-final handling of abbreviations is not reproduced.
    """
    if not isinstance(text, str):
        raise TypeError(f"text must be a str, got {type(text).__name__}")
    tokens = []
    for piece in _PIECE_RE.findall(text.lower().replace("--", " -- ")):
        parts = [piece] if piece.startswith("<") else _COMMA_RE.split(piece)
        for part in filter(None, parts):
            tokens.extend(_split_word(part))
    return [t for t in tokens if t not in _COCO_PUNCTUATION]


# --------------------------------------------------------------------------------- validation


def _check_inputs(predictions: Sequence[str], references: References) -> list[list[str]]:
    """Validate; return the references as one list of strings per sample."""
    if isinstance(predictions, str) or isinstance(references, str):
        raise TypeError("predictions and references must be sequences of samples, not one str")
    if len(predictions) != len(references):
        raise ValueError(
            f"predictions and references must have one entry per sample, got "
            f"{len(predictions)} predictions and {len(references)} references"
        )
    if not predictions:
        raise ValueError("need at least one sample, got empty predictions and references")
    refs = []
    for i, (pred, ref) in enumerate(zip(predictions, references, strict=True)):
        if not isinstance(pred, str):
            raise TypeError(f"predictions[{i}] must be a str, got {type(pred).__name__}")
        ref = [ref] if isinstance(ref, str) else list(ref)
        if not ref or not all(isinstance(r, str) and r.strip() for r in ref):
            raise ValueError(f"references[{i}] must be one or more non-empty str, got {ref!r}")
        refs.append(ref)
    return refs


# --------------------------------------------------------------------------------- exact match

_ARTICLES_RE = re.compile(r"\b(a|an|the)\b")
_PUNCT_TABLE = str.maketrans(string.punctuation, " " * len(string.punctuation))


def normalize_answer(text: str) -> str:
    """Lower-case, punctuation -> spaces, drop the articles a / an / the, collapse whitespace."""
    text = text.lower().translate(_PUNCT_TABLE)
    return " ".join(_ARTICLES_RE.sub(" ", text).split())


def exact_match(predictions: Sequence[str], references: References) -> float:
    """EM@1 on 0-100: a sample counts when its prediction equals any normalised reference."""
    refs = _check_inputs(predictions, references)
    hits = [
        normalize_answer(p) in {normalize_answer(r) for r in rs}
        for p, rs in zip(predictions, refs, strict=True)
    ]
    return 100.0 * sum(hits) / len(hits)


# --------------------------------------------------------------------------------- BLEU, ROUGE-L

# COCO's smoothing constants: a precision with no n-grams at all is ~0, never a division by 0.
_TINY, _SMALL = 1e-15, 1e-9


def _ngrams(tokens: Sequence[str], n: int) -> Counter:
    return Counter(tuple(tokens[i : i + n]) for i in range(len(tokens) - n + 1))


def bleu_tokens(
    hypotheses: Sequence[Sequence[str]],
    references: Sequence[Sequence[Sequence[str]]],
    max_n: int = 4,
) -> list[float]:
    """Corpus BLEU-1..max_n on 0-100 over tokenised text, the COCO scorer's formula.

    Clipped n-gram counts and hypothesis lengths are summed over the corpus; the effective
    reference length of a sample is the reference length closest to its hypothesis (the shorter on
    a tie); brevity penalty `exp(1 - r / c)` when the corpus hypothesis length c is below r.
    """
    correct, guess = [0] * max_n, [0] * max_n
    hyp_len = ref_len = 0
    for hyp, refs in zip(hypotheses, references, strict=True):
        hyp_len += len(hyp)
        ref_len += min((abs(len(r) - len(hyp)), len(r)) for r in refs)[1]
        for n in range(1, max_n + 1):
            counts = _ngrams(hyp, n)
            best = Counter()
            for r in refs:
                best |= _ngrams(r, n)  # max count of each n-gram over the references
            correct[n - 1] += sum(min(c, best[g]) for g, c in counts.items())
            guess[n - 1] += max(len(hyp) - n + 1, 0)
    ratio = (hyp_len + _TINY) / (ref_len + _SMALL)
    penalty = math.exp(1 - 1 / ratio) if ratio < 1 else 1.0
    scores, product = [], 1.0
    for n in range(max_n):
        product *= (correct[n] + _TINY) / (guess[n] + _SMALL)
        scores.append(100.0 * penalty * product ** (1 / (n + 1)))
    return scores


def _lcs(a: Sequence[str], b: Sequence[str]) -> int:
    row = [0] * (len(b) + 1)
    for x in a:
        prev_diag = 0
        for j, y in enumerate(b, 1):
            prev_diag, row[j] = row[j], prev_diag + 1 if x == y else max(row[j], row[j - 1])
    return row[-1]


def rouge_l_tokens(
    hypotheses: Sequence[Sequence[str]], references: Sequence[Sequence[Sequence[str]]]
) -> float:
    """Mean ROUGE-L F-score on 0-100 (COCO: beta 1.2, best precision and best recall over refs)."""
    scores = []
    for hyp, refs in zip(hypotheses, references, strict=True):
        lcs = [_lcs(r, hyp) for r in refs]
        prec = max(lc / len(hyp) if hyp else 0.0 for lc in lcs)
        rec = max(lc / len(r) for lc, r in zip(lcs, refs, strict=True))
        beta2 = ROUGE_BETA**2
        scores.append((1 + beta2) * prec * rec / (rec + beta2 * prec) if prec and rec else 0.0)
    return 100.0 * sum(scores) / len(scores)


def _tokenized(predictions: Sequence[str], references: References):
    refs = _check_inputs(predictions, references)
    hyps = [coco_tokenize(p) for p in predictions]
    ref_tokens = [[coco_tokenize(r) for r in rs] for rs in refs]
    for i, rs in enumerate(ref_tokens):
        if not all(rs):
            raise ValueError(f"references[{i}] has a reference with no tokens: {refs[i]!r}")
    return hyps, ref_tokens


def bleu(predictions: Sequence[str], references: References, max_n: int = 4) -> dict[str, float]:
    """Corpus BLEU-1..max_n on 0-100 of text, tokenised with `coco_tokenize`."""
    if not isinstance(max_n, int) or max_n < 1:
        raise ValueError(f"max_n must be an int >= 1, got {max_n!r}")
    scores = bleu_tokens(*_tokenized(predictions, references), max_n=max_n)
    return {f"BLEU-{n + 1}": s for n, s in enumerate(scores)}


def rouge_l(predictions: Sequence[str], references: References) -> float:
    """Mean ROUGE-L on 0-100 of text, tokenised with `coco_tokenize`."""
    return rouge_l_tokens(*_tokenized(predictions, references))


# --------------------------------------------------------------------------------- COCO scorer


def coco_unavailable_reason() -> str | None:
    """Why the COCO scorer cannot run here, or None when pycocoevalcap and Java are present."""
    if importlib.util.find_spec("pycocoevalcap") is None:
        return "pycocoevalcap is not installed (install the [eval] extra: pycocoevalcap==1.2)"
    if shutil.which("java") is None:
        return "Java is not on PATH (the COCO PTB tokeniser and METEOR run on Java)"
    return None


def coco_caption_scores(predictions: Sequence[str], references: References) -> TextScores:
    """BLEU-1..4, METEOR and ROUGE-L on 0-100 from pycocoevalcap, PTB-tokenised (needs Java).

    When the package or Java is missing, every metric is listed as unavailable with the reason.
    """
    refs = _check_inputs(predictions, references)
    reason = coco_unavailable_reason()
    if reason is not None:
        return TextScores({}, dict.fromkeys(COCO_NAMES, reason), len(predictions), "coco")
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.meteor.meteor import Meteor
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    tokenizer = PTBTokenizer()
    try:  # it runs Java on a temporary file written beside the package
        gts = tokenizer.tokenize({i: [{"caption": r} for r in rs] for i, rs in enumerate(refs)})
        res = tokenizer.tokenize({i: [{"caption": p}] for i, p in enumerate(predictions)})
    except (OSError, subprocess.SubprocessError) as err:
        why = f"the COCO PTB tokenizer failed: {err}"
        return TextScores({}, dict.fromkeys(COCO_NAMES, why), len(predictions), "coco")
    if len(res) != len(predictions) or len(gts) != len(refs):
        why = "the COCO PTB tokenizer returned fewer lines than it was given"
        return TextScores({}, dict.fromkeys(COCO_NAMES, why), len(predictions), "coco")
    scores, unavailable = {}, {}
    bleus, _ = Bleu(4).compute_score(gts, res, verbose=0)
    scores.update({name: 100.0 * float(s) for name, s in zip(BLEU_NAMES, bleus, strict=True)})
    try:
        meteor = Meteor()
        try:
            scores["METEOR"] = 100.0 * float(meteor.compute_score(gts, res)[0])
        finally:
            meteor.meteor_p.kill()
    except (OSError, ValueError) as err:
        unavailable["METEOR"] = f"the METEOR jar failed: {err}"
    scores["ROUGE-L"] = 100.0 * float(Rouge().compute_score(gts, res)[0])
    return TextScores(scores, unavailable, len(predictions), "coco")


def caption_metrics(
    predictions: Sequence[str], references: References, backend: str = "auto"
) -> TextScores:
    """BLEU-1..4, METEOR, ROUGE-L and EM@1 on 0-100 (the paper's reasoning table).

    predictions: one decoded answer per sample; references: one str or several per sample.
    backend: "coco" (pycocoevalcap; metrics unavailable without it or Java), "python" (no extra
    needed; METEOR unavailable), or "auto" ("coco" when it can run, else "python").
    """
    if backend not in ("auto", "coco", "python"):
        raise ValueError(f"backend must be 'auto', 'coco' or 'python', got {backend!r}")
    if backend == "auto":
        backend = "python" if coco_unavailable_reason() else "coco"
    if backend == "coco":
        result = coco_caption_scores(predictions, references)
        scores, unavailable = dict(result.scores), dict(result.unavailable)
    else:
        scores = bleu(predictions, references) | {"ROUGE-L": rouge_l(predictions, references)}
        reason = coco_unavailable_reason() or "not requested (backend='python')"
        unavailable = {"METEOR": f"needs the COCO scorer: {reason}"}
    scores["EM@1"] = exact_match(predictions, references)
    return TextScores(scores, unavailable, len(predictions), backend)
