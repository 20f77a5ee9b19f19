"""What both engines are (edgevr.runtime.Engine on torch, edgevr.deploy.DeployEngine on an artifact): the loop
driver over one backend, answered through one signature. Callers get engines from edgevr.engine.open_engine and
use only this surface; nothing outside the engines reaches into their driver or backend. Torch-free."""

from __future__ import annotations

from edgevr.constraint import per_row
from edgevr.driver import FAST_MODES, Call, Driver
from edgevr.errors import EdgevrError
from edgevr.framecache import FrameCache
from edgevr.request import Request
from edgevr.result import Result
from edgevr.sequence import Plan


class LoopEngine:
    driver: Driver
    keep_logits: bool = False
    modes: tuple = FAST_MODES  # what this engine answers in (torch adds the naive oracle)
    batch_rows: int | None = None  # rows one call runs together (None: any)

    @property
    def frame_cache(self) -> FrameCache | None:
        return self.driver.frame_cache

    @property
    def text(self):
        """The tokenizer side: encode_user_text, decode, chat_prompt, max_positions (None: unbounded)."""
        return self.driver.be.text

    @property
    def eos_ids(self) -> set:
        return set(self.driver.be.eos_ids)

    @property
    def has_reasoner(self) -> bool:
        return self.driver.be.has_reasoner()

    def preprocess(self, image):
        """The image as this engine's encoder takes it (.n_tokens: its LLM tokens)."""
        return self.driver.be.preprocess(image)

    def plan(self, images: list, prompt: str, mode: str = "loop") -> Plan:
        """The sequence layout of one sample (images: preprocessed, or anything with .n_tokens), unrun."""
        return self.driver.plan(images, prompt, baseline=mode == "baseline")

    def answer(self, image, prompt: str, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
               **hooks) -> Result:
        return self.answer_batch([image], [prompt], mode, tau, max_new_tokens, **hooks)[0]

    def answer_request(self, image, req: Request, **hooks) -> Result:
        """A Request, already checked when it was made."""
        first = None if req.pass1_prompt is None else [req.pass1_prompt]
        return self.answer(image, req.prompt, req.mode, req.tau, req.max_new_tokens, constraint=req.constraint,
                           pass1_prompts=first, **hooks)

    def answer_batch(self, images, prompts, mode: str = "loop", tau: float = 0.9, max_new_tokens: int = 32,
                     force_tokens: list[int] | None = None, on_token=None, should_stop=None,
                     constraint=None, pass1_prompts: list[str] | None = None) -> list[Result]:
        """images[b]: sample b's image, or its k images. force_tokens (validation): decode by feeding these tokens
        instead of the argmax (teacher forcing); `tokens` is still each step's argmax. on_token(b, token) as each
        token is decoded; should_stop() is checked after pass 1, after the re-encode and before each decode step
        (stopped before the first token: no tokens). constraint: an
        edgevr.constraint.Constraint for every sample, or a list with one per sample (None: free text).
        pass1_prompts (mode loop): per sample, what pass 1 reads instead of its prompt (the mismatched-question
        control)."""
        if mode not in self.modes:
            raise EdgevrError(f"unknown mode {mode!r} for the {self.describe()['backend']} backend; use one of "
                              f"{', '.join(self.modes)}")
        rows = per_row(constraint, len(images))
        call = Call(mode, tau, max_new_tokens, self.keep_logits, force_tokens, on_token, should_stop, rows,
                    pass1_prompts)
        if self.batch_rows is None or len(images) <= self.batch_rows:
            return self._run(images, prompts, call)
        out = []
        for b in range(0, len(images), self.batch_rows):
            part = slice(b, b + self.batch_rows)
            hook = None if on_token is None else (lambda i, t, b=b: on_token(b + i, t))
            call = Call(mode, tau, max_new_tokens, self.keep_logits, force_tokens, hook, should_stop,
                        rows and per_row(rows[part], len(images[part])), pass1_prompts and pass1_prompts[part])
            out += self._run(images[part], prompts[part], call)
        return out

    def _run(self, images, prompts, call: Call) -> list[Result]:
        return self.driver.answer_batch(images, prompts, call)

    def describe(self) -> dict:
        raise NotImplementedError
