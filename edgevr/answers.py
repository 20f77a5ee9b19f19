"""Turning free-form model replies into answers: MCQ letters, navigation actions, judge scores.

All parsers return None instead of guessing when a reply is empty, malformed or ambiguous.

parse_choice precedence (first rule that finds anything decides; two different letters within
one rule means ambiguous -> None; a letter past the last option -> None):
  1. the whole reply is one letter, optionally wrapped: "B", "b", "(B)", "B)", "B.", "**B**"
  2. an explicit answer marker: "Answer: C", "the answer is C", "correct option is (c)"
  3. a lettered mention: "option D", "choice B", "(B)", "B)" or "B." opening the reply
  4. a standalone capital letter: "D because ...", "A or B" (-> ambiguous). A capital "A"
     followed by an ordinary word ("A person is waiting") is the article, not option A;
     "I" is always the pronoun. Lower-case letters only count in rules 1-3, and there only
     when not followed by a word, so "the answer is a person ..." is not option A.
  5. option text: options whose normalised text (lower case, no punctuation, no articles)
     occurs in the reply; when one found option contains another, the longest wins; unrelated
     matches are ambiguous. Failing that, a reply of two or more words occurring inside exactly one option.
"""

import json
import re

from edgevr.constants import ACTIONS

LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"

# Words that may follow a capital "A" used as a letter ("A or B", "A because ...").
_AFTER_LETTER = {
    "or", "and", "because", "since", "as", "is", "seems", "looks", "vs", "versus", "nor",
    "but", "then", "would", "should", "could", "fits", "matches", "describes", "best",
    "also", "not", "was", "for", "here", "instead",
}

_MARKER = re.compile(
    r"\b(?:answer|option|choice)\s*(?:is|would\s+be|should\s+be|will\s+be|:|=|-)\s*"
    r"(?:option\s*|choice\s*|letter\s*)?[\(\[\*\"']*\s*([A-Za-z])(?![A-Za-z0-9'])(.{0,12})",
    re.IGNORECASE | re.DOTALL,
)
_LETTERED = [
    re.compile(r"\b(?:option|choice|letter)\s+[\(\[\*\"']*([A-Za-z])(?![A-Za-z0-9'])(.{0,12})",
               re.IGNORECASE | re.DOTALL),
    re.compile(r"[\(\[]\s*([A-Za-z])\s*[\)\]]()"),
    re.compile(r"^[\s\*\"'>#-]*([A-Za-z])\s*[\).:](?![A-Za-z0-9])()"),
]
_STANDALONE = re.compile(r"(?<![A-Za-z0-9'’\-])([A-Z])(?![A-Za-z0-9'’\-])(\s+[A-Za-z]+)?")


def _norm(text: str) -> str:
    words = re.sub(r"[^a-z0-9]+", " ", re.sub(r"['’]", "", text.lower())).split()
    return " ".join(w for w in words if w not in ("a", "an", "the"))


def _index(letter: str, n: int) -> int | None:
    i = LETTERS.index(letter.upper())
    return i if i < n else None


def _pick(letters: list[str], n: int) -> tuple[bool, int | None]:
    """(decided, index): decided is False when the rule found no letter at all."""
    distinct = {c.upper() for c in letters}
    if not distinct:
        return False, None
    if len(distinct) > 1:
        return True, None
    return True, _index(distinct.pop(), n)


def _letter_ok(letter: str, tail: str) -> bool:
    """False when the letter reads as prose: "answer is a person ...", "A person ...", "I think"."""
    m = re.match(r"\s+([A-Za-z]+)", tail)
    if not m:
        return True
    if letter.islower():
        return False
    if letter in "AI":
        return m.group(1).lower() in _AFTER_LETTER
    return True


def parse_choice(reply: str, options: list[str]) -> int | None:
    n = min(len(options), len(LETTERS))
    text = (reply or "").strip()
    if not text or n == 0:
        return None

    bare = text.strip(" \t\n*_\"'`()[]{}.:,;!")
    if len(bare) == 1 and bare.isalpha() and bare.isascii():
        return _index(bare, n)

    decided, idx = _pick([m.group(1) for m in _MARKER.finditer(text) if _letter_ok(m.group(1), m.group(2))], n)
    if decided:
        return idx

    lettered = [m.group(1) for rx in _LETTERED for m in rx.finditer(text) if _letter_ok(m.group(1), m.group(2))]
    decided, idx = _pick(lettered, n)
    if decided:
        return idx

    standalone = []
    for m in _STANDALONE.finditer(text):
        letter = m.group(1)
        if letter == "I" or not _letter_ok(letter, m.group(2) or ""):
            continue
        standalone.append(letter)
    decided, idx = _pick(standalone, n)
    if decided:
        return idx

    return _match_text(text, options[:n])


def _match_text(text: str, options: list[str]) -> int | None:
    said = f" {_norm(text)} "
    found = [(i, _norm(o)) for i, o in enumerate(options) if _norm(o) and f" {_norm(o)} " in said]
    if found:
        longest = max(len(o) for _, o in found)
        top = {o for _, o in found if len(o) == longest}
        winners = [i for i, o in found if o in top]
        if len(top) > 1:
            return None
        # every other match must be part of the winner, or the reply names two options
        if any(f" {o} " not in f" {next(iter(top))} " for _, o in found):
            return None
        return winners[0] if len(winners) == 1 else None
    said = said.strip()
    if len(said.split()) < 2:
        return None
    inside = [i for i, o in enumerate(options) if f" {said} " in f" {_norm(o)} "]
    return inside[0] if len(inside) == 1 else None


_FENCE = re.compile(r"```[a-zA-Z]*")
_OBJECT = re.compile(r"\{[^{}]*\}")
_ACTION_KV = re.compile(r"""["']?action["']?\s*[:=]\s*["']?([A-Za-z_]+)""", re.IGNORECASE)


def parse_action(reply: str) -> str | None:
    """First {"action": ...} object in the reply; code fences, prose, single quotes and case
    are tolerated. Unknown actions and replies without an action object give None."""
    text = _FENCE.sub(" ", reply or "")
    for blob in _OBJECT.findall(text):
        value = None
        for candidate in (blob, blob.replace("'", '"')):
            try:
                obj = json.loads(candidate)
            except ValueError:
                continue
            if isinstance(obj, dict):
                keys = {str(k).strip().lower(): v for k, v in obj.items()}
                value = keys.get("action")
                break
        if value is None:
            m = _ACTION_KV.search(blob)
            value = m.group(1) if m else None
        if value is None:
            continue
        if not isinstance(value, str):
            return None
        value = value.strip().lower()
        return value if value in ACTIONS else None
    return None


_NUM = r"(\d+(?:\.\d+)?)"
_SCORE_PATTERNS = [
    re.compile(_NUM + r"\s*(?:/|out\s+of)\s*5(?![\d.])", re.IGNORECASE),
    re.compile(r"\bscore\b\s*(?:is|of|would\s+be|:|=)?\s*[\*\"'\[(]*\s*" + _NUM, re.IGNORECASE),
    re.compile(r"\brat(?:e|ing)\b\s*(?:this|it|the\s+\w+)?\s*(?:is|as|at|of|:|=)?\s*(?:an?\s+)?[\*\"'\[(]*\s*" + _NUM,
               re.IGNORECASE),
    re.compile(r"\*\*\s*" + _NUM + r"\s*\*\*"),
]


def _score(value: str) -> int | None:
    f = float(value)
    if f != int(f) or not 1 <= f <= 5:
        return None
    return int(f)


def parse_judge_score(reply: str) -> int | None:
    """1-5 from "Score: 4", "4/5", "**3**", "I'd rate this a 5 out of 5", or a reply whose only
    number is the score. Out-of-range or fractional scores give None."""
    text = reply or ""
    for rx in _SCORE_PATTERNS:
        m = rx.search(text)
        if m:
            return _score(m.group(1))
    numbers = re.findall(r"(?<![\d.])" + _NUM + r"(?![\d.])", text)
    return _score(numbers[0]) if len(numbers) == 1 else None
