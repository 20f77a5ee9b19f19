"""The settings of one `edgevr eval` run; every field but `out` is also a flag (edgevr.cliargs)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from edgevr.cliargs import POSITIVE_INT, SEED, TOKENS, UNIT, ModelArgs, Range, arg, size_type
from edgevr.constants import BACKENDS, MODES, TASKS


@dataclass
class EvalConfig(ModelArgs):  # model, reasoner, order, ablation, dtype, quant, seed (keyword-only)
    task: str = field(metadata=arg(choices=TASKS, required=True))
    tau: float = field(default=0.9, metadata=arg("adaptive: answer from pass 1 when p(first token) > tau", type=UNIT))
    backend: str = field(default="torch", metadata=arg(choices=BACKENDS))
    artifact: str | None = field(default=None, metadata=arg("artifact directory for --backend onnx"))
    data: str = field(default="synthetic", metadata=arg(
        "a JSONL file (episodes JSONL for navigation), or synthetic; mementos also synthetic-order "
        "(sequences whose description needs the frame order)"))
    data_seed: int = field(default=0, metadata=arg("seed of the synthetic data / navigation episodes", type=SEED))
    synthetic_n: int | None = field(default=None, metadata=arg(
        "intentions: scenes generated, the test split (10%%) is evaluated (default 1000); "
        "mementos: sequences (default 100)", type=Range(int, 1, 10 ** 7)))
    size: tuple[int, int] | None = field(default=None, metadata=arg(
        "WxH of generated images: intentions 640x360, mementos frames and navigation views 320x240",
        type=size_type))
    limit: int | None = field(default=None, metadata=arg("the first N samples only", type=POSITIVE_INT))
    skip_bad: bool = field(default=False, metadata=arg(
        "skip and count bad rows (unparsable rows, undecodable images, extreme aspect ratios) instead of stopping"))
    max_new_tokens: int = field(default=32, metadata=arg(type=TOKENS))
    # mementos
    frames: str = field(default="grid", metadata=arg(
        "mementos: the frames composed into one grid image, or given as one k-image prompt", choices=("grid", "multi")))
    max_frames: int | None = field(default=None, metadata=arg(
        "mementos --frames multi: at most N frames per item, subsampled evenly (first and last kept)",
        type=Range(int, 1, 10 ** 6)))
    judge_model: str | None = field(default=None, metadata=arg(
        "mementos: a preset or checkpoint run as the judge, or rules (deterministic rules for synthetic-order "
        "references, edgevr.judge.RuleJudge: not an LLM judge)"))
    judge_url: str | None = field(default=None, metadata=arg(
        "mementos: an OpenAI-compatible server (API key from $EDGEVR_JUDGE_API_KEY)"))
    judge_name: str = field(default="default", metadata=arg("the model name sent to --judge-url"))
    # navigation
    episodes: int = field(default=20, metadata=arg("navigation episodes", type=POSITIVE_INT))
    max_steps: int = field(default=30, metadata=arg("navigation steps per episode", type=Range(int, 1, 10 ** 6)))
    history: int = field(default=1, metadata=arg(
        "navigation: the last K camera views in the prompt as one K-image prompt, oldest first (1: the current view)",
        type=Range(int, 1, 10 ** 6)))
    free_text: bool = field(default=False, metadata=arg(
        "navigation: decode free text (by default replies are constrained to the action JSON schema)"))
    letter_choice: bool = field(default=False, metadata=arg(
        "intentions: constrain the answer to one of the option letters (a choice constraint; default: free text)"))
    mismatched_question: bool = field(default=False, metadata=arg(
        "intentions, people-split rows: pass 1 reads the question about another person of the scene, pass 2 and "
        "the answer the real one (issue 27's control of the loop's hint; --mode loop)"))
    sim: str = field(default="navsim", metadata=arg(choices=("navsim", "habitat")))
    scene: str | None = field(default=None, metadata=arg("--sim habitat: the scene file"))
    goals: str | None = field(default=None, metadata=arg(
        "--sim habitat: JSON {goal name: [x, y]} in navsim's floor frame"))
    mode: str = field(default="loop", metadata=arg(choices=MODES))
    out: str = field(default="", metadata=arg(cli=False))  # "" = default_out(cfg)

    @property
    def uses_reasoner(self) -> bool:
        return not (self.mode == "baseline" or self.ablation == "duplicate_image")


# Settings that may change between a run and its --resume.
RESUMABLE = {"out", "limit", "skip_bad", "episodes"}


def default_out(cfg: EvalConfig) -> str:
    name = Path(cfg.model).name if cfg.backend == "torch" else Path(cfg.artifact or "artifact").name
    parts = [name, cfg.mode] + ([cfg.order] if cfg.order != "image_first" else []) + (
        [cfg.ablation] if cfg.ablation else []) + ([f"history{cfg.history}"] if cfg.history > 1 else []) + (
        ["suffix"] if cfg.pass2_layout == "suffix" else []) + (["free-text"] if cfg.free_text else []) + (["letters"] if cfg.letter_choice else []) + (
        ["mismatched"] if cfg.mismatched_question else [])
    return str(Path("runs") / cfg.task / "-".join(parts))
