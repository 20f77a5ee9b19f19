"""The recipe of the shipped `mini-social` model: a Qwen2.5-VL-architecture model trained from random
initialisation on the synthetic social scenes (edgevr.synth), then its visual reasoner.

    python training/mini/train.py --out runs/mini --seed 0              # the shipped model (~30 min, 2 cores)
    python training/mini/train.py --out runs/mini --seed 0 --resume     # continues an interrupted run
    python training/mini/train.py --out runs/mini --seed 0 --install    # ... and copies it to edgevr/models/
    python training/mini/train.py --out /tmp/m --budget tiny            # a few steps of a tinier model (the test)

Steps, each resumable (a finished step is skipped, an interrupted one continues from its last checkpoint):
  data       OUT/data: train scenes (synth seed 100+SEED, default and --hard splits) and validation scenes
             (200+SEED); the benchmarks' test split uses seed 900 (training never sees it); rows are the
             intention MCQ (mcq_*.jsonl) and free-text questions about the scene's own attributes (text_*.jsonl)
  tokenizer  OUT/tokenizer: byte-level BPE trained on the training text, the Qwen special tokens and chat template
  stage 0    OUT/stage0: the whole backbone (vision tower, merger, LLM) from random init on the plain model's
             sequences (edgevr.loop.two_pass_loss on baseline plans with train_encoder=True), both orders;
             metrics.jsonl, checkpoints/; the result is saved fp16 as a checkpoint directory (OUT/stage0/model)
  stage 1    OUT/stage1 (image_first) and OUT/stage1-prompt_first: the reasoner on the frozen fp16 backbone,
             loaded through edgevr's checkpoint loader, trained by `edgevr train` (edgevr.train.train)
  package    OUT/mini-social: the checkpoint + reasoner/ + reasoner-prompt_first/ + TRAINING.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

NAME = "mini-social"
TEST_SEED = 900  # the benchmarks' held-out split (benchmarks/mini/): never generated here
TRAIN_SEED, VAL_SEED = 100, 200  # + --seed

PHRASES = {
    "wait": "stands back and waits for their turn",
    "interrupt": "walks up to the desk and leans in to interrupt",
    "calm_signal": "raises one hand to signal the robot",
    "urgent_signal": "waves both arms urgently at the robot",
    "interact_while_waiting": "looks at a phone while waiting",
}
DESCRIBE = ("Describe the scene.", "What do you see in this picture?", "Describe what is happening at the desk.")


@dataclass
class Budget:
    scenes: int  # training scenes per split (default and hard)
    val_scenes: int  # validation scenes per split
    size: tuple[int, int]  # rendered frame size (the processor's max_pixels decides the model's input)
    vocab: int
    steps0: int  # warmup (5%) + cosine decay
    batch0: int
    lr0: float
    steps1: int
    batch1: int
    lr1: float
    stage1_rows: int  # MCQ rows the reasoner trains on
    save_every: int
    val_rows: int  # validation MCQ rows scored at the end of each stage
    tiny_model: bool = False  # the tiny-qwen2.5-vl shapes instead of mini-social's (the test)
    restarts0: tuple = ()  # stage 0 goes on after steps0 with these (steps, peak lr / lr0) cosine cycles
    feature_penalty: float = 1e-3  # x mean square of the image features (see stage0)
    image_only0: int = 0  # stage 0's first steps sample the free-text rows only (no MCQ: see stage0)

    @property
    def total0(self) -> int:
        return self.steps0 + sum(n for n, _ in self.restarts0)


def lr_factor(step: int, b: Budget) -> float:
    """Stage 0's schedule: transformers' warmup + cosine over steps0 (the same arithmetic), then the restarts."""
    warmup = max(1, b.steps0 // 20)
    if step < b.steps0:
        if step < warmup:
            return float(step) / float(max(1, warmup))
        progress = float(step - warmup) / float(max(1, b.steps0 - warmup))
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * float(0.5) * 2.0 * progress)))
    at = b.steps0
    for n, scale in b.restarts0:
        if step < at + n:
            return scale * 0.5 * (1.0 + math.cos(math.pi * (step - at) / n))
        at += n
    return 0.0


BUDGETS = {
    "full": Budget(scenes=2000, val_scenes=150, size=(320, 180), vocab=1024, steps0=900, batch0=16, lr0=5e-4,
                   steps1=200, batch1=8, lr1=1e-3, stage1_rows=2400, save_every=100, val_rows=300, image_only0=300),
    "tiny": Budget(scenes=6, val_scenes=2, size=(96, 54), vocab=320, steps0=8, batch0=4, lr0=3e-3, steps1=3,
                   batch1=2, lr1=1e-3, stage1_rows=8, save_every=4, val_rows=4, tiny_model=True, image_only0=2),
}


def log(msg: str) -> None:
    print(f"[mini {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --- data --------------------------------------------------------------------------------------------------------
def describe(info: dict) -> str:
    side, other = info["side"], "right" if info["side"] == "left" else "left"
    text = (f"A robot with {info['robot_accent']} lights stands behind the information desk, talking with a visitor "
            f"in a {info['visitor_shirt']} shirt on the {other}. The person on the {side} wears a "
            f"{info['person_shirt']} shirt and {PHRASES[info['label']]}.")
    if "bystander" in info:
        text += (f" Further back on the {other}, a person in a {info['bystander_shirt']} shirt "
                 f"{PHRASES[info['bystander']]}.")
    if info.get("occluded"):
        text += f" A plant hides part of the person on the {side}."
    return text + f" On the wall: a {info['wall'][0]} and a {info['wall'][1]}."


def text_rows(s, rel: str) -> list[dict]:
    """Free-text questions about a scene, answered from what render_scene drew: a description, and two short
    questions whose answers only the image can give (the vision tower's most direct signal)."""
    q = DESCRIBE[int(s.id.rsplit("_", 1)[1]) % len(DESCRIBE)]
    phrase = PHRASES[s.label]
    return [{"image": rel, "question": q, "answer": describe(s.info)},
            {"image": rel, "question": f"What is the person on the {s.side} doing?",
             "answer": phrase[0].upper() + phrase[1:] + "."},
            {"image": rel, "question": f"What colour is the shirt of the person on the {s.side}?",
             "answer": s.info["person_shirt"].capitalize() + "."},
            {"image": rel, "question": "What colour are the robot's lights?",
             "answer": s.info["robot_accent"].capitalize() + "."},
            {"image": rel, "question": "What is on the wall?",
             "answer": f"A {s.info['wall'][0]} and a {s.info['wall'][1]}."}]


def write_rows(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows), encoding="utf-8")


def write_split(out: Path, name: str, seed: int, n: int, size, variants: int = 0) -> dict:
    """mcq_NAME.jsonl + text_NAME.jsonl and images/: n default and n hard scenes, interleaved; `variants` more
    MCQ rows per scene with other questions and options."""
    import random

    from edgevr.synth import QUESTIONS, build_mcq, make_sample

    (out / "images").mkdir(parents=True, exist_ok=True)
    mcq, text = [], []
    for i in range(n):
        for hard in (False, True):
            s = make_sample(i, seed, size, hard=hard)
            rel = f"images/{s.id}.png"
            if not (out / rel).is_file():  # rows changed, pictures did not: only rendered and saved once
                s.image.save(out / rel, format="PNG")
            mcq.append(s.row(rel) | {"hard": hard})
            for v in range(variants):
                rng = random.Random(f"edgevr-mini-mcq:{s.id}:{v}")
                options, answer = build_mcq(rng, s.label, s.side)
                mcq.append(s.row(rel) | {"question": rng.choice(QUESTIONS), "options": options, "answer": answer,
                                         "answer_text": options[answer], "hard": hard})
            text += text_rows(s, rel)
    write_rows(out / f"mcq_{name}.jsonl", mcq)
    write_rows(out / f"text_{name}.jsonl", text)
    return {"scenes": 2 * n, "mcq_rows": len(mcq), "text_rows": len(text), "synth_seed": seed}


def make_data(out: Path, b: Budget, seed: int) -> dict:
    done = out / "done.json"
    want = {"scenes": b.scenes, "val_scenes": b.val_scenes, "size": list(b.size), "seed": seed, "rows": 3}
    if done.is_file() and json.loads(done.read_text()).get("want") == want:
        return json.loads(done.read_text())["sizes"]
    log(f"data: rendering {2 * (b.scenes + b.val_scenes)} scenes into {out}")
    sizes = {"train": write_split(out, "train", TRAIN_SEED + seed, b.scenes, b.size, variants=1),
             "val": write_split(out, "val", VAL_SEED + seed, b.val_scenes, b.size)}
    done.write_text(json.dumps({"want": want, "sizes": sizes}, indent=1) + "\n")
    return sizes


# --- tokenizer ---------------------------------------------------------------------------------------------------
def corpus(data: Path) -> list[str]:
    from edgevr.synth import format_mcq

    out = ["You are a helpful assistant.", "system", "user", "assistant"]
    for line in (data / "mcq_train.jsonl").read_text().splitlines():
        r = json.loads(line)
        out += [format_mcq(r["question"], r["options"]), f"{chr(65 + r['answer'])}) {r['options'][r['answer']]}"]
    for line in (data / "text_train.jsonl").read_text().splitlines():
        r = json.loads(line)
        out += [r["question"], r["answer"]]
    return out


def make_tokenizer(data: Path, out: Path, vocab: int):
    """A byte-level BPE over the training text, deterministic; the Qwen special tokens first (ids 0-6)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    from edgevr.backbones.qwen_like import QWEN_SPECIALS, QWEN_TEMPLATE

    if not (out / "tokenizer.json").is_file():
        tok = Tokenizer(models.BPE())
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        tok.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(vocab_size=vocab, special_tokens=QWEN_SPECIALS, show_progress=False,
                                      initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), min_frequency=2)
        tok.train_from_iterator(corpus(data), trainer=trainer)
        fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                       chat_template=QWEN_TEMPLATE)
        tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        fast.save_pretrained(str(tmp))
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(str(out), local_files_only=True)


# --- stage 0: the backbone from random init ------------------------------------------------------------------------
def architecture(b: Budget):
    from edgevr.presets import PRESETS, SHIPPED

    p = SHIPPED[NAME]
    if b.tiny_model:
        t = PRESETS["tiny-qwen2.5-vl"]
        p = replace(p, text=t.text, vision=t.vision, image=dict(min_pixels=56 * 56, max_pixels=28 * 28 * 12))
    return p


def new_backbone(b: Budget, tok, seed: int):
    import torch
    import transformers

    from edgevr.backbones import ADAPTERS
    from edgevr.presets import build_config, build_image_processor

    p = architecture(b)
    cfg = build_config(p, tok)
    cfg._attn_implementation = "sdpa"
    torch.manual_seed(seed)
    model = getattr(transformers, ADAPTERS[p.kind].model_class)(cfg)
    model.generation_config.eos_token_id = cfg.get_text_config().eos_token_id
    model.generation_config.pad_token_id = cfg.get_text_config().pad_token_id
    bb = ADAPTERS[p.kind](model, tok, build_image_processor(p.kind, p.image), name=NAME)
    with torch.no_grad():  # image features start at the token embeddings' scale (transformers' init: 5x larger)
        bb.model.model.visual.merger.mlp[-1].weight.mul_(0.2)
    return bb


def train_config(**kw):
    from edgevr.train import TrainConfig

    return TrainConfig(image_height=0, max_answer_tokens=96, **kw)


def stage0_examples(bb, data: Path):
    """(image_first examples, prompt_first examples) over the same training rows (MCQ and text)."""
    from edgevr.datasets import read_train_files
    from edgevr.train import Examples

    records = read_train_files([data / "mcq_train.jsonl", data / "text_train.jsonl"]).records
    return tuple(Examples(bb, records, train_config(order=o), cache=64) for o in ("image_first", "prompt_first"))


def save_stage0(path: Path, bb, opt, sched, step: int) -> None:
    from safetensors.torch import save_file

    from edgevr.files import atomic_dir, write_json
    from edgevr.train.checkpoint import optimizer_to_files, rng_state

    with atomic_dir(path) as tmp:
        save_file({k: v.contiguous() for k, v in bb.model.state_dict().items()}, str(tmp / "model.safetensors"))
        ot, om = optimizer_to_files(opt)
        save_file({k: v.contiguous() for k, v in ot.items()}, str(tmp / "optimizer.safetensors"))
        write_json(tmp / "optimizer.json", om)
        rt, rm = rng_state()
        save_file({k: v.contiguous() for k, v in rt.items()}, str(tmp / "rng.safetensors"))
        write_json(tmp / "rng.json", rm)
        write_json(tmp / "state.json", {"step": step, "scheduler": sched.state_dict()})


def load_stage0(path: Path, bb, opt, sched) -> int:
    from safetensors.torch import load_file

    from edgevr.train.checkpoint import optimizer_from_files, set_rng_state

    bb.model.load_state_dict(load_file(str(path / "model.safetensors")))
    opt.load_state_dict(optimizer_from_files(load_file(str(path / "optimizer.safetensors")),
                                             json.loads((path / "optimizer.json").read_text())))
    state = json.loads((path / "state.json").read_text())
    sched.load_state_dict(state["scheduler"])
    set_rng_state(load_file(str(path / "rng.safetensors")), json.loads((path / "rng.json").read_text()))
    return int(state["step"])


def stage0(out: Path, data: Path, tok, b: Budget, seed: int, resume: bool, stop_after: int, progress: bool) -> dict:
    """Trains the whole backbone; returns its summary. Three of every four samples are image_first.
    Trained jointly from scratch, the LLM first learns the text and pushes the image features to a large constant
    (measured: feature norm 1.5 -> 420 in 800 steps, varying 0.5% between images, no behaviour learned), so the loss
    adds feature_penalty x the features' mean square, which keeps them near the token embeddings' scale; and even
    so (second attempt) the LLM learnt to ignore the image (loss with shuffled images equal to 1e-4 after 400 steps),
    so the first image_only0 steps sample only the free-text rows, whose answers are the image's facts."""
    import torch
    from tqdm import tqdm
    from edgevr.loop import two_pass_loss
    from edgevr.train.data import global_batch
    from edgevr.train.metrics import append_metrics, eval_loss, mcq_accuracy, truncate_metrics

    out.mkdir(parents=True, exist_ok=True)
    bb = new_backbone(b, tok, seed)
    bb.model.train()
    params = list(bb.model.parameters())
    first, second = stage0_examples(bb, data)
    n = len(first)
    n_mcq = len((data / "mcq_train.jsonl").read_text().splitlines())  # the MCQ rows come first, then the text rows
    opt = torch.optim.AdamW(params, lr=b.lr0, betas=(0.9, 0.95), weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, b))
    ckpt, metrics = out / "checkpoint", out / "metrics.jsonl"
    start = load_stage0(ckpt, bb, opt, sched) if resume and (ckpt / "state.json").is_file() else 0
    if start:
        truncate_metrics(metrics, start)
        log(f"stage 0: resuming at step {start}")
    else:
        metrics.unlink(missing_ok=True)
        torch.manual_seed(seed)
    total = b.total0
    feats = []
    hook = bb.model.model.visual.merger.register_forward_hook(lambda mod, args, o: feats.append(o))
    bar = tqdm(total=total, initial=start, desc="stage 0 (backbone)", disable=not progress, dynamic_ncols=True)
    t0, every, row = time.time(), max(1, total // 20), {}
    for step in range(start, total):
        m, at = (n - n_mcq, n_mcq) if step < b.image_only0 else (n, 0)
        batch = global_batch(step, 4 * m, b.batch0, seed)
        parts = [(first, [at + k % m for k in batch if k < 3 * m]), (second, [at + k % m for k in batch if k >= 3 * m])]
        tokens = sum(ex.n_tokens(i) for ex, idx in parts for i in idx)
        loss_sum = 0.0
        for ex, idx in parts:
            if idx:
                images, plans, answers = ex.batch(idx, plain=True)
                feats.clear()
                loss, _ = two_pass_loss(bb, None, images, plans, answers, reduction="sum", train_encoder=True)
                square = torch.cat(feats).float().pow(2).mean()
                (loss / tokens + b.feature_penalty * square * (len(idx) / b.batch0)).backward()
                loss_sum += float(loss.detach())
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
        lr = sched.get_last_lr()[0]
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        row = dict(step=step + 1, loss=loss_sum / tokens, feature_rms=round(float(square.detach()) ** 0.5, 4), lr=lr,
                   grad_norm=grad_norm, tokens=tokens,
                   time_s=round(time.time() - t0, 2))
        append_metrics(metrics, row)
        bar.set_postfix(loss=f"{row['loss']:.3f}", refresh=False)
        bar.update(1)
        if not progress and ((step + 1) % every == 0 or step + 1 == total):
            log(f"stage 0: step {step + 1}/{total} loss {row['loss']:.4f} lr {lr:.2e} ({row['time_s']:.0f} s)")
        if (step + 1) % b.save_every == 0 or step + 1 == total or step + 1 == stop_after:
            save_stage0(ckpt, bb, opt, sched, step + 1)
        if (step + 1) % (2 * b.save_every) == 0 and step + 1 < total:
            acc = mcq_accuracy(bb, None, str(data / "mcq_val.jsonl"), b.val_rows // 3, 0, mode="baseline")
            feats.clear()
            append_metrics(metrics, dict(step=step + 1, val_mcq_acc_baseline=acc, val_rows=b.val_rows // 3))
            log(f"stage 0: step {step + 1}: validation MCQ accuracy {acc:.3f} ({b.val_rows // 3} rows)")
        if step + 1 == stop_after and step + 1 < total:
            bar.close()
            log(f"stage 0: stopped after step {stop_after} (--stop-after); continue with --resume")
            return {}
    bar.close()
    hook.remove()
    bb.model.eval()
    model_dir = out / "model"
    save_checkpoint_dir(bb, model_dir)
    from edgevr.datasets import read_train_files
    from edgevr.train import Examples

    val = read_train_files([data / "mcq_val.jsonl"]).records[:b.val_rows]
    vex = Examples(bb, val, train_config(), cache=64)
    summary = dict(steps=total, wall_s=round(time.time() - t0, 1), final_loss=row.get("loss"),
                   val_loss_plain=eval_loss(bb, None, vex, batch_size=8, plain=True),
                   val_mcq_acc_baseline=mcq_accuracy(bb, None, str(data / "mcq_val.jsonl"), b.val_rows, 0,
                                                     mode="baseline"))
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def save_checkpoint_dir(bb, path: Path) -> None:
    """The backbone as an fp16 checkpoint directory (config, safetensors, tokenizer, preprocessor config)."""
    import copy

    import torch

    from edgevr.files import atomic_dir

    from edgevr.presets import _quiet_transformers

    with atomic_dir(path) as tmp, _quiet_transformers():
        m = copy.deepcopy(bb.model).to(torch.float16)
        m.save_pretrained(str(tmp))
        bb.tokenizer.save_pretrained(str(tmp))
        bb.image_processor.save_pretrained(str(tmp))


# --- stage 1: the reasoner, by `edgevr train` -------------------------------------------------------------------------
def stage1(out: Path, data: Path, model_dir: Path, b: Budget, seed: int, order: str, steps: int, resume: bool,
           progress: bool) -> dict:
    from edgevr.train import train

    if (out / "summary.json").is_file() and (out / "reasoner" / "reasoner.json").is_file():
        return json.loads((out / "summary.json").read_text())
    rows, val = stage1_files(data, b)
    cfg = train_config(model=str(model_dir), data=str(rows), val_data=str(val), out=str(out), stage=1, lr=b.lr1,
                       steps=steps, batch_size=b.batch1,
                       warmup=0.05, order=order, seed=seed, save_every=b.save_every, keep=1,
                       resume=resume and (out / "checkpoints").is_dir(), progress=progress)
    log(f"stage 1 ({order}): {steps} steps of the reasoner on {b.stage1_rows} MCQ rows")
    return train(cfg)


def stage1_files(data: Path, b: Budget) -> tuple[Path, Path]:
    """The reasoner's training rows (the first stage1_rows MCQ rows) and validation rows, beside their images."""
    files = []
    for name, n in (("train", b.stage1_rows), ("val", b.val_rows)):
        f = data / f"mcq_{name}_head{n}.jsonl"
        f.write_text("".join(r + "\n" for r in (data / f"mcq_{name}.jsonl").read_text().splitlines()[:n]))
        files.append(f)
    return files[0], files[1]


def untrained_val_loss(model_dir: Path, val: Path, b: Budget, order: str) -> float:
    """Validation pass-2 loss of the loop with the untrained reasoner (zero unmerger: exactly no hint)."""
    from edgevr.backbones import load_backbone
    from edgevr.datasets import read_train_files
    from edgevr.reasoner import VisualReasoner
    from edgevr.train import Examples, eval_loss

    bb = load_backbone(str(model_dir))
    ex = Examples(bb, read_train_files([val]).records, train_config(order=order), cache=64)
    return eval_loss(bb, VisualReasoner.for_backbone(bb, order=order), ex, batch_size=8)


# --- package ---------------------------------------------------------------------------------------------------
def git_commit() -> dict:
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "edgevr", "training"],
                                    capture_output=True, text=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None}
    return {"commit": head, "dirty": dirty}


def machine() -> dict:
    import torch
    import transformers

    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").is_file() else ""
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "python":
            platform.python_version(), "torch": torch.__version__, "transformers": transformers.__version__,
            "load_avg_at_end": list(os.getloadavg())}


def package(out: Path, model_dir: Path, reasoners: dict, training: dict) -> Path:
    from edgevr.files import atomic_dir, write_json

    dest = out / NAME
    with atomic_dir(dest) as tmp:
        for f in model_dir.iterdir():
            shutil.copy(f, tmp / f.name)
        for sub, r in reasoners.items():
            (tmp / sub).mkdir()
            for name in ("reasoner.safetensors", "reasoner.json"):
                shutil.copy(r / name, tmp / sub / name)
        write_json(tmp / "TRAINING.json", training)
    return dest


def size_mb(d: Path) -> float:
    return round(sum(f.stat().st_size for f in d.rglob("*") if f.is_file()) / 1e6, 2)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--seed", type=int, default=0, help="model init, data order and the training scenes (0-99)")
    p.add_argument("--budget", default="full", choices=sorted(BUDGETS))
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--stop-after", type=int, default=0, help="stop stage 0 after this step (checkpointed)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (on the shared 2-core box one "
                   "thread ran a step in 2.6 s where two took 10 s: OpenMP threads spin against other processes)")
    p.add_argument("--install", action="store_true", help=f"copy the result to edgevr/models/{NAME}")
    args = p.parse_args(argv)
    from edgevr.errors import EdgevrError

    if not 0 <= args.seed < 100:
        raise SystemExit(f"train.py: error: --seed must be in 0-99 (training scenes use synth seed {TRAIN_SEED}+SEED, "
                         f"validation {VAL_SEED}+SEED, the test split {TEST_SEED})")
    import torch

    torch.set_num_threads(args.threads)
    b, out, t_start, commit = BUDGETS[args.budget], Path(args.out), time.time(), git_commit()
    progress = sys.stderr.isatty()
    try:
        out.mkdir(parents=True, exist_ok=True)
        walls = {}
        t = time.time()
        sizes = make_data(out / "data", b, args.seed)
        tok = make_tokenizer(out / "data", out / "tokenizer", b.vocab)
        walls["data_tokenizer_s"] = round(time.time() - t, 1)
        t = time.time()
        s0_dir = out / "stage0"
        if (s0_dir / "summary.json").is_file() and (s0_dir / "model" / "config.json").is_file():
            s0 = json.loads((s0_dir / "summary.json").read_text())
        else:
            s0 = stage0(s0_dir, out / "data", tok, b, args.seed, args.resume, args.stop_after, progress)
            if not s0:
                return 0
        walls["stage0_s"] = round(time.time() - t, 1)
        log(f"stage 0: {json.dumps(s0)}")
        model_dir, reasoners, s1 = s0_dir / "model", {}, {}
        for order, sub, steps in (("image_first", "reasoner", b.steps1),
                                  ("prompt_first", "reasoner-prompt_first", max(1, b.steps1 * 2 // 3))):
            t = time.time()
            run = out / ("stage1" if order == "image_first" else f"stage1-{order}")
            summary = stage1(run, out / "data", model_dir, b, args.seed, order, steps, args.resume, progress)
            summary["val_loss_untrained_loop"] = untrained_val_loss(model_dir, stage1_files(out / "data", b)[1], b,
                                                                    order)
            walls[f"stage1_{order}_s"] = round(time.time() - t, 1)
            reasoners[sub] = run / "reasoner"
            s1[order] = {k: summary.get(k) for k in ("steps", "val_loss", "val_loss_untrained_loop", "global_batch")}
            log(f"stage 1 ({order}): {json.dumps(s1[order])}")
        training = {"model": NAME, "recipe": "training/mini/train.py", "command": " ".join(
            ["python", "training/mini/train.py", *(argv if argv is not None else sys.argv[1:])]),
            **commit, "seed": args.seed, "budget": args.budget, "settings": asdict(b) | {"size": list(b.size)},
            "data": {"train_synth_seed": TRAIN_SEED + args.seed, "val_synth_seed": VAL_SEED + args.seed,
                     "test_synth_seed_reserved": TEST_SEED, **sizes},
            "stage0": s0, "stage1": s1, "wall_s": walls | {"total_this_invocation_s": round(time.time() - t_start, 1)},
            "machine": machine()}
        dest = package(out, model_dir, reasoners, training)
        log(f"packaged {dest} ({size_mb(dest)} MB)")
        if args.install:
            from edgevr.files import atomic_dir
            from edgevr.presets import MODELS_DIR

            with atomic_dir(MODELS_DIR / NAME) as tmp:
                shutil.copytree(dest, tmp, dirs_exist_ok=True)
            log(f"installed into {MODELS_DIR / NAME}")
    except EdgevrError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
