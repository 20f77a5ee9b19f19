"""Structured outputs: a Constraint (JSON schema, any JSON object, regex, choice, Lark/GBNF grammar) compiled and
checked once by llguidance when it is made, and the Guide that masks each greedy step of one call (one matcher per
batch row) so that only tokens the grammar allows can be chosen, and end-of-sequence only where it can end.
Torch-free: the deploy runtime uses it as the torch runtime does. llguidance is the `structured` extra (Python >= 3.11).

JSON is constrained to json.dumps's default layout (", " and ": ", no other whitespace), the layout the prompts'
examples use; a schema's own "x-guidance" options override it."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgevr.errors import EdgevrError

KINDS = ("json_schema", "json_object", "regex", "choice", "grammar")
JSON_LAYOUT = {"whitespace_flexible": False, "item_separator": ", ", "key_separator": ": "}


def _llg():
    try:
        import llguidance
    except ImportError:
        raise EdgevrError("structured outputs need llguidance: pip install 'edgevr[structured]' "
                          "(Python >= 3.11)") from None
    return llguidance


def one_line(message: str) -> str:
    """llguidance's multi-line messages (a caret under the error) as one line: the first line and the 'error:' one."""
    lines = [ln.strip() for ln in str(message).splitlines() if ln.strip()]
    detail = [ln for ln in lines[1:] if ln.lower().startswith("error")]
    return " ".join(lines[:1] + detail[:1])[:300]


@dataclass(frozen=True)
class Constraint:
    """kind: one of KINDS. spec: json_schema the schema as JSON text (or a dict), regex the pattern, choice the
    strings (a non-empty list), grammar a Lark or GBNF grammar, json_object nothing."""

    kind: str
    spec: str | tuple = ""
    grammar: str = field(init=False, repr=False, compare=False)  # llguidance's grammar, checked

    def __post_init__(self):
        if self.kind not in KINDS:
            raise EdgevrError(f"unknown constraint {self.kind!r}; use one of {', '.join(KINDS)}")
        spec = _normal_spec(self.kind, self.spec)
        object.__setattr__(self, "spec", spec)
        object.__setattr__(self, "grammar", _compile(self.kind, spec))

    @classmethod
    def json_schema(cls, schema: dict | str) -> "Constraint":
        return cls("json_schema", schema)

    @classmethod
    def json_object(cls) -> "Constraint":
        return cls("json_object")

    @classmethod
    def regex(cls, pattern: str) -> "Constraint":
        return cls("regex", pattern)

    @classmethod
    def choice(cls, options) -> "Constraint":
        return cls("choice", options)

    @classmethod
    def lark(cls, text: str) -> "Constraint":
        return cls("grammar", text)

    @property
    def schema(self) -> dict | None:
        """The JSON schema answers must validate against (json_object: any object); None for text constraints."""
        if self.kind == "json_schema":
            return json.loads(self.spec)
        return {"type": "object"} if self.kind == "json_object" else None

    def describe(self) -> dict:
        return {"kind": self.kind, "spec": list(self.spec) if self.kind == "choice" else self.spec}


def _normal_spec(kind: str, spec):
    if kind == "json_object":
        if spec not in ("", None, {}):
            raise EdgevrError("a json_object constraint takes no schema (use json_schema)")
        return ""
    if kind == "choice":
        if isinstance(spec, str) or not isinstance(spec, (list, tuple)) or not spec:
            raise EdgevrError("a choice constraint needs a non-empty list of strings")
        if not all(isinstance(s, str) and s for s in spec):
            raise EdgevrError("every choice must be a non-empty string")
        return tuple(spec)
    if kind == "json_schema":
        if isinstance(spec, str):
            try:
                spec = json.loads(spec)
            except ValueError as e:
                raise EdgevrError(f"the JSON schema is not valid JSON: {e}") from None
        if not isinstance(spec, dict):
            raise EdgevrError(f"a JSON schema must be a JSON object, got {type(spec).__name__}")
        return json.dumps(spec, sort_keys=True)
    if not isinstance(spec, str) or not spec:
        raise EdgevrError(f"a {kind} constraint needs a non-empty string")
    return spec


def _compile(kind: str, spec) -> str:
    llg = _llg()
    try:
        if kind in ("json_schema", "json_object"):
            grammar = llg.LLMatcher.grammar_from_json_schema(spec or '{"type": "object"}', defaults=JSON_LAYOUT)
        else:
            grammar = llg.grammar_from({"regex": "regex", "choice": "choice", "grammar": "grammar"}[kind],
                                       list(spec) if kind == "choice" else spec)
    except ValueError as e:
        raise EdgevrError(f"invalid {kind}: {one_line(e)}") from None
    error = llg.LLMatcher.validate_grammar(grammar)
    if error and not error.startswith("WARNING"):
        raise EdgevrError(f"invalid {kind}: {one_line(error)}")
    return grammar


def schema_file(path) -> Constraint:
    """A JSON schema read from a file (`run --json-schema`, `bench --json-schema`, the dora node's --schema)."""
    path = Path(path)
    if not path.is_file():
        raise EdgevrError(f"{path}: no such schema file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise EdgevrError(f"{path}: cannot read the schema ({e})") from None
    try:
        return Constraint.json_schema(text)
    except EdgevrError as e:
        raise EdgevrError(f"{path}: {e}") from None


def action_schema(actions) -> dict:
    """The navigation reply: exactly {"action": one of actions}."""
    return {"type": "object", "properties": {"action": {"enum": list(actions)}}, "required": ["action"],
            "additionalProperties": False}


# --- decoding under a constraint --------------------------------------------------------------------------------
def tokenizer(tokenizer_json: str, eos_ids) -> object:
    """llguidance's tokenizer over a tokenizer.json, with the model's end-of-sequence tokens (~ms on small
    vocabularies; callers keep one per engine)."""
    return _llg().LLTokenizer(tokenizer_json, eos_token=sorted(int(t) for t in eos_ids))


class Guide:
    """One call's constraints, one matcher per batch row (None: that row is free). allowed(width) is the (B, width)
    mask of the next step; advance(b, token) feeds row b's chosen token."""

    def __init__(self, constraints: list, tok):
        llg = _llg()
        self.tok = tok
        self.matchers = [None if c is None else llg.LLMatcher(tok, c.grammar, log_level=0) for c in constraints]
        for m in self.matchers:
            if m is not None and m.is_error():
                raise EdgevrError(f"the constraint does not fit this tokenizer: {one_line(m.get_error())}")
        self.bitmask = np.full((len(constraints), (tok.vocab_size + 31) // 32), -1, dtype=np.int32)
        self._fresh = False

    def allowed(self, width: int) -> np.ndarray:
        """(B, width) bool: the tokens each row may take next (a free row: all); ids past the tokenizer's: none."""
        if not self._fresh:
            for b, m in enumerate(self.matchers):
                if m is not None:
                    m.unsafe_compute_mask_ptr(self.bitmask[b].ctypes.data, self.bitmask[b].nbytes)
            self._fresh = True
        bits = np.unpackbits(self.bitmask.view(np.uint8), axis=1, bitorder="little").astype(bool)
        out = np.ones((len(self.matchers), width), dtype=bool)
        n = min(width, self.tok.vocab_size)
        for b, m in enumerate(self.matchers):
            if m is not None:
                out[b, :n], out[b, n:] = bits[b, :n], False
        return out

    def advance(self, b: int, token: int) -> None:
        m = self.matchers[b]
        if m is not None and not m.consume_token(int(token)):
            raise EdgevrError(f"constrained decoding took a token the grammar refuses ({token}): "
                              f"{one_line(m.get_error())}")
        self._fresh = False

    def text(self, b: int, tokens: list[int], eos_ids) -> str:
        """Row b's answer: the bytes the grammar accepted (no stripping: a regex may match whitespace), or None
        for a free row (the caller decodes it as usual)."""
        if self.matchers[b] is None:
            return None
        return self.tok.decode_str([t for t in tokens if t not in eos_ids])


def per_row(constraint, n: int) -> list | None:
    """A constraint for every row (one Constraint, or a list with one per row, None where free) or None."""
    if constraint is None:
        return None
    rows = list(constraint) if isinstance(constraint, (list, tuple)) else [constraint] * n
    if len(rows) != n:
        raise EdgevrError(f"{len(rows)} constraints for {n} samples")
    if not all(c is None or isinstance(c, Constraint) for c in rows):
        raise EdgevrError("a constraint must be an edgevr.constraint.Constraint")
    return rows if any(c is not None for c in rows) else None
