"""Scoring Mementos-style image-sequence descriptions against a reference description.

Three scorers:
  - an LLM judge (the paper's LLM-as-judge protocol): the judge model reads both descriptions
    and replies with a 1-5 score; HttpJudge talks to any OpenAI-compatible server, LocalJudge
    runs any model edgevr can load. Both have complete(prompt) -> reply, reply(prediction, reference)
    and score(prediction, reference).
  - RuleJudge (`--judge-model rules`), deterministic rules for edgevr.synth_seq's references only:
    not an LLM judge, and not the paper's metric; it has reply() and score() like the LLM judges.
  - overlap_score, a deterministic ROUGE-L F1 for offline runs. It is a text overlap
    (not the paper's metric) and must be reported as such.
"""

import json
import re
import urllib.error
import urllib.request
from dataclasses import dataclass

from edgevr.answers import parse_judge_score
from edgevr.errors import EdgevrError

OVERLAP_METRIC = "text overlap, ROUGE-L F1 (not the paper's metric)"

JUDGE_SYSTEM = "You are a strict, fair evaluator of image-sequence descriptions."

JUDGE_PROMPT = """\
You are given the ground-truth description of a sequence of images and a description written by a model.
Rate how well the model description matches the ground truth: the objects, people, actions, their order,
and what happens overall. Penalise hallucinated objects or events and missing key events.

Scale:
5 - fully consistent with the ground truth, no hallucinations
4 - mostly consistent, minor omissions or small errors
3 - partially consistent, some key events missing or wrong
2 - mostly inconsistent, few correct elements
1 - unrelated or completely wrong

Ground truth:
{reference}

Model description:
{prediction}

Reply with one line in the form "Score: N" where N is an integer from 1 to 5."""


def build_judge_prompt(prediction: str, reference: str) -> str:
    return JUDGE_PROMPT.format(prediction=prediction.strip(), reference=reference.strip())


def _tokens(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def _lcs(a: list[str], b: list[str]) -> int:
    prev = [0] * (len(b) + 1)
    for x in a:
        cur = [0]
        for j, y in enumerate(b):
            cur.append(prev[j] + 1 if x == y else max(prev[j + 1], cur[j]))
        prev = cur
    return prev[-1]


def overlap_score(prediction: str, reference: str) -> float:
    """ROUGE-L F1 over lower-cased word tokens, in [0, 1]; 0 when either side has no words."""
    p, r = _tokens(prediction), _tokens(reference)
    if not p or not r:
        return 0.0
    lcs = _lcs(p, r)
    if lcs == 0:
        return 0.0
    precision, recall = lcs / len(p), lcs / len(r)
    return 2 * precision * recall / (precision + recall)


RULES_JUDGE = "rules"  # the --judge-model value that picks RuleJudge
# synth_seq's events (synth_seq.EVENTS, the words its references use first) and the other phrasings RuleJudge reads
EVENT_PHRASES = {
    "approach": ("walks up to", "walks up", "walks toward", "walks towards", "walks closer", "approaches",
                 "approaching", "comes closer", "comes up to", "comes toward", "comes towards", "moves closer",
                 "moves toward", "moves towards", "gets closer"),
    "leave": ("walks away", "moves away", "goes away", "walks off", "backs away", "steps back", "leaves", "leaving"),
    "wave": ("waves", "waving", "waved", "raises a hand", "raises one hand", "raises their hand", "raises his hand",
             "raises her hand"),
}
END_PHRASES = {"close": ("close to", "near", "next to"), "far": ("far from", "far away")}


def _mentions(text: str, phrases: dict) -> list[str]:
    """The keys of `phrases` in the order the text mentions them (whole words, case-insensitive), one per place."""
    low, found = text.lower(), {}
    for key, ps in phrases.items():
        for p in ps:
            for m in re.finditer(r"\b" + re.escape(p) + r"\b", low):
                found.setdefault(m.start(), key)
    return [found[k] for k in sorted(found)]


def story_events(text: str) -> list[str]:
    """The synth_seq events ("approach", "leave", "wave") a description states, in its order, repeats merged."""
    events = _mentions(text, EVENT_PHRASES)
    return [e for i, e in enumerate(events) if i == 0 or e != events[i - 1]]


def story_end(text: str) -> str | None:
    """Where the description leaves the person ("close" or "far"; its last such phrase), or None."""
    ends = _mentions(text, END_PHRASES)
    return ends[-1] if ends else None


@dataclass
class RuleJudge:
    """A deterministic rule-based scorer for edgevr.synth_seq's references, NOT an LLM judge and not the paper's
    metric: it reads both texts as a list of events by fixed phrases (EVENT_PHRASES: synth_seq's own wording and a
    few listed synonyms; no negation, no other paraphrase) and, where stated, the person's end place
    (END_PHRASES), and scores the description's events D against the reference's R:
      5  D == R (the phases in the reference's order, nothing else)
      4  R in order within D, with other events between or around them
      3  some but not all of R, and no event outside R
      2  all of R in another order, or some of R beside an event outside R
      1  none of R (gibberish, or only wrong events)
    then one point less (never below 1) when both state an end place and they differ. A reference that states
    none of the events gets no score (None: counted as unparsed), so it says nothing outside synth_seq's data."""

    name: str = RULES_JUDGE

    def judge(self, prediction: str, reference: str) -> tuple[int | None, dict]:
        ref, got = story_events(reference), story_events(prediction or "")
        why = {"reference": ref, "description": got, "reference_end": story_end(reference),
               "description_end": story_end(prediction or "")}
        if not ref:
            return None, why
        rest = iter(got)
        if got == ref:
            score = 5
        elif all(e in rest for e in ref):  # ref is a subsequence of got
            score = 4
        else:
            hit = [e for e in ref if e in got]
            score = 1 if not hit else 3 if len(hit) < len(ref) and set(got) <= set(ref) else 2
        if why["reference_end"] and why["description_end"] and why["reference_end"] != why["description_end"]:
            score = max(1, score - 1)
        return score, why

    def reply(self, prediction: str, reference: str) -> str:
        score, why = self.judge(prediction, reference)
        detail = (f"reference events {'>'.join(why['reference']) or '-'} (end {why['reference_end'] or '-'}), "
                  f"description's {'>'.join(why['description']) or '-'} (end {why['description_end'] or '-'})")
        if score is None:
            return f"No score: the reference states none of synth_seq's events; {detail}"
        return f"Score: {score} ({detail})"

    def score(self, prediction: str, reference: str) -> int | None:
        return self.judge(prediction, reference)[0]


def _endpoint(url: str) -> str:
    url = url.rstrip("/")
    if url.endswith("/chat/completions"):
        return url
    if url.endswith("/v1"):
        return url + "/chat/completions"
    return url + "/v1/chat/completions"


@dataclass
class HttpJudge:
    """An OpenAI-compatible /v1/chat/completions judge at temperature 0. url may be the server
    root ("http://host:8000"), its /v1, or the full endpoint."""

    url: str
    model: str
    api_key: str | None = None
    timeout: float = 60.0
    max_tokens: int = 32

    def complete(self, prompt: str) -> str:
        endpoint = _endpoint(self.url)
        body = json.dumps({
            "model": self.model,
            "messages": [{"role": "system", "content": JUDGE_SYSTEM}, {"role": "user", "content": prompt}],
            "temperature": 0,
            "max_tokens": self.max_tokens,
        }).encode()
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(endpoint, data=body, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                raw = resp.read()
        except urllib.error.HTTPError as e:
            detail = " ".join(e.read().decode("utf-8", "replace").split())[:200]
            raise EdgevrError(f"judge {endpoint}: HTTP {e.code} {detail}".rstrip()) from None
        except (urllib.error.URLError, TimeoutError, OSError) as e:
            reason = getattr(e, "reason", e)
            raise EdgevrError(f"judge {endpoint}: cannot connect: {reason}") from None
        try:
            return json.loads(raw)["choices"][0]["message"]["content"] or ""
        except (ValueError, KeyError, IndexError, TypeError):
            raise EdgevrError(f"judge {endpoint}: response is not a chat completion: {raw[:200]!r}") from None

    def reply(self, prediction: str, reference: str) -> str:
        return self.complete(build_judge_prompt(prediction, reference))

    def score(self, prediction: str, reference: str) -> int | None:
        return parse_judge_score(self.reply(prediction, reference))


BLANK_SIDE = 56  # the smallest image every preset's processor accepts without upscaling tricks


@dataclass
class LocalJudge:
    """The judge prompt answered by any model edgevr can load, in baseline mode (one greedy pass, no reasoner).
    The runtime's prompts always carry one image, so the judge gets a blank mid-grey square and is told to
    ignore it; everything it needs is in the text. `engine` is anything with edgevr's answer()."""

    engine: object
    name: str = ""
    max_new_tokens: int = 16

    @classmethod
    def load(cls, model: str, dtype: str = "fp32", seed: int = 0) -> "LocalJudge":
        from edgevr.engine import EngineSpec, open_engine

        return cls(open_engine(EngineSpec(model=model, reasoner=None, dtype=dtype, seed=seed)), name=model)

    def complete(self, prompt: str) -> str:
        from PIL import Image

        blank = Image.new("RGB", (BLANK_SIDE, BLANK_SIDE), (128, 128, 128))
        text = f"{JUDGE_SYSTEM} The image is blank: ignore it.\n\n{prompt}"
        return self.engine.answer(blank, text, mode="baseline", max_new_tokens=self.max_new_tokens).answer

    def reply(self, prediction: str, reference: str) -> str:
        return self.complete(build_judge_prompt(prediction, reference))

    def score(self, prediction: str, reference: str) -> int | None:
        return parse_judge_score(self.reply(prediction, reference))
