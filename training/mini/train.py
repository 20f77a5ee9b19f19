"""The recipe of the shipped `mini-social` model: a Qwen2.5-VL-architecture model trained from random
initialisation on the synthetic social scenes (edgevr.synth), then its visual reasoner.

    python training/mini/train.py --out runs/mini --seed 0              # the shipped model (51 min: 1 thread, AVX-512 2-core box)
    python training/mini/train.py --out runs/mini --seed 0 --resume     # continues an interrupted run
    python training/mini/train.py --out runs/mini --seed 0 --install    # ... and copies it to edgevr/models/
    python training/mini/train.py --out /tmp/m --budget tiny            # a few steps of a tinier model (the test)

Steps, each resumable (a finished step is skipped, an interrupted one continues from its last checkpoint):
  data       OUT/data: train scenes (synth seed 100+SEED, default and --hard splits, and with Budget.people the
             people split) and validation scenes (200+SEED); the benchmarks' test split uses seed 900 (training
             never sees it); rows are the intention MCQ (mcq_*.jsonl) and free-text questions about the scene's own
             attributes (text_*.jsonl; per person in the people split)
  tokenizer  OUT/tokenizer: byte-level BPE trained on the training text, the Qwen special tokens and chat template
  stage V    OUT/stageV: the vision tower and merger alone, supervised per image token from what render_scene
             drew (V1: who is there, their pose, shirt, the robot's lights; V2: + the asked-about person's
             behaviour and side at every token; people-split scenes: each person at their own tokens only), on
             scenes rendered on the fly (see stage_vision)
  stage 0    OUT/stage0: the LLM and the merger on stage V's tower (frozen blocks), on the plain model's sequences
             (edgevr.loop.two_pass_loss on baseline plans), both orders; free-text rows first, then MCQ, then the
             letter phases, the last with half its image rows in the loop's pass-2 layout (the image twice);
             metrics.jsonl, checkpoint/; the result is saved fp16 as a checkpoint directory (OUT/stage0/model)
  stage 1    OUT/stage1 (image_first), OUT/stage1-prompt_first and OUT/stage1-no_mlp (the ablation's): the
             reasoner on the frozen fp16 backbone, loaded through edgevr's checkpoint loader, trained by
             `edgevr train` (edgevr.train.train); OUT/walls.json: each stage's wall, summed over invocations
  package    OUT/mini-social: the checkpoint + reasoner/ + reasoner-prompt_first/ + reasoner-no_mlp/ + TRAINING.json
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
MCQ_TOKENS = 16  # an MCQ answer is a behaviour phrase and its letter (mcq_text)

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
    steps1: int  # the image-first reasoner (one epoch of stage1_rows)
    batch1: int
    lr1: float
    stage1_rows: int  # MCQ rows the reasoner trains on
    save_every: int
    val_rows: int  # validation MCQ rows scored at the end of each stage
    tiny_model: bool = False  # the tiny-qwen2.5-vl shapes instead of mini-social's (the test)
    image_only0: int = 0  # stage 0's first steps sample the free-text rows only (no MCQ: see stage0)
    stepsV: int = 0  # stage V1 (the vision tower, per-token supervision on scenes rendered on the fly)
    batchV: int = 32
    lrV: float = 1e-3
    stepsV2: int = 0  # stage V2 (V1 + the scene's answer at every token)
    lrV2: float = 5e-4
    stepsL: int = 0  # stage 0's letter phase L1 after steps0: the MCQ's letter step as text alone (letter_batch)
    lettersL: int = 32  # letter rows a step (half as many in L2)
    lrL: float = 5e-4  # 50 steps of warmup, then constant
    stepsL2: int = 0  # L2: image MCQ rows beside letter rows (L1 alone leaves the model unable to name the behaviour)
    imagesL2: int = 12
    lrL2: float = 3e-4  # 30 steps of warmup, constant, then linear to 0 over the last fifth
    stepsL3: int = 0  # L3: image MCQ and free-text rows, half and half (after L2 every answer ended in a letter)
    lrL3: float = 2e-4  # 10 steps of warmup, constant, then linear to 0 over the last fifth
    pass2_share: float = 0.0  # L3's image rows taught in the loop's pass-2 layout (the image twice)
    pass2_share0: float = 0.0  # the same in the main phase and L2 (issue 27: a backbone that knows the two-image layout)
    people: int = 0  # people-split scenes per split (edgevr.synth.make_people_sample) in the data and stage V
    random_hint: bool = False  # half the pass-2 rows re-encode the second span with a RandomHint (issue 27)
    steps1_ablations: int = 0  # the prompt-first and no-MLP reasoners (0: steps1); the wall bound leaves them fewer

    @property
    def total0(self) -> int:
        return self.steps0 + self.stepsL + self.stepsL2 + self.stepsL3


def lr_factor(step: int, b: Budget) -> float:
    """Stage 0's schedule: transformers' warmup + cosine over steps0 (the same arithmetic), then the letter phases."""
    warmup = max(1, b.steps0 // 20)
    if step < b.steps0:
        if step < warmup:
            return float(step) / float(max(1, warmup))
        progress = float(step - warmup) / float(max(1, b.steps0 - warmup))
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * float(0.5) * 2.0 * progress)))
    k = step - b.steps0
    if k < b.stepsL:
        return b.lrL / b.lr0 * min(1.0, (k + 1) / 50)
    k -= b.stepsL
    if k < b.stepsL2:
        return b.lrL2 / b.lr0 * min(1.0, (k + 1) / 30, (b.stepsL2 - k) / max(1.0, b.stepsL2 / 5))
    k -= b.stepsL2
    return b.lrL3 / b.lr0 * min(1.0, (k + 1) / 10, (b.stepsL3 - k) / max(1.0, b.stepsL3 / 5))


BUDGETS = {
    "full": Budget(scenes=2000, val_scenes=150, size=(320, 180), vocab=1024, steps0=1400, batch0=16, lr0=8e-4,
                   steps1=500, batch1=8, lr1=3e-4, stage1_rows=4000, save_every=100, val_rows=300, image_only0=500,
                   stepsL=900, stepsL2=300, stepsL3=150, pass2_share=0.5, steps1_ablations=200,
                   stepsV=1000, batchV=32, lrV=1e-3, stepsV2=400),
    # the shipped model's (issue 27): the people split beside the old scenes (stage V per person, stage 0's rows)
    # and 40% of the main phase's and L2's image rows in the paper's pass-2 layout (half the image twice, half a
    # random hint)
    "v2": Budget(scenes=2000, val_scenes=150, size=(320, 180), vocab=1024, steps0=1400, batch0=16, lr0=8e-4,
                 steps1=500, batch1=8, lr1=3e-4, stage1_rows=4000, save_every=100, val_rows=300, image_only0=500,
                 stepsL=900, stepsL2=300, stepsL3=150, pass2_share=0.5, pass2_share0=0.4, people=2000, random_hint=True,
                 steps1_ablations=200, stepsV=1000, batchV=32, lrV=1e-3, stepsV2=400),
    "tiny": Budget(scenes=6, val_scenes=2, size=(96, 54), vocab=320, steps0=8, batch0=4, lr0=3e-3, steps1=3,
                   steps1_ablations=2,
                   batch1=2, lr1=1e-3, stage1_rows=8, save_every=4, val_rows=4, tiny_model=True, image_only0=2, stepsL=2, stepsL2=2, stepsL3=2, lettersL=2,
                   imagesL2=2, pass2_share=0.5, pass2_share0=0.4, people=3, random_hint=True,
                   stepsV=4, batchV=2, stepsV2=2),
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
    """Free-text questions about a scene, answered from what render_scene drew: a description, short questions
    whose answers only the image can give, and two yes/no checks of one MCQ caption against the image (a caption
    of the true behaviour and one of another: the MCQ's per-option step, asked alone)."""
    import random

    from edgevr.synth import BEHAVIOURS, CAPTIONS

    q = DESCRIBE[int(s.id.rsplit("_", 1)[1]) % len(DESCRIBE)]
    phrase = PHRASES[s.label]
    rng = random.Random(f"edgevr-mini-yesno:{s.id}")
    other = rng.choice([x for x in BEHAVIOURS if x != s.label])
    checks = [{"image": rel, "question": f'Does this describe the person on the {s.side}: "'
                                         f'{rng.choice(CAPTIONS[b]).format(side=s.side)}" Answer yes or no.',
               "answer": "Yes." if b == s.label else "No."} for b in (s.label, other)]
    return checks + [{"image": rel, "question": q, "answer": describe(s.info)},
            {"image": rel, "question": f"What is the person on the {s.side} doing?",
             "answer": phrase[0].upper() + phrase[1:] + "."},
            {"image": rel, "question": f"What colour is the shirt of the person on the {s.side}?",
             "answer": s.info["person_shirt"].capitalize() + "."},
            {"image": rel, "question": "What colour are the robot's lights?",
             "answer": s.info["robot_accent"].capitalize() + "."},
            {"image": rel, "question": "What is on the wall?",
             "answer": f"A {s.info['wall'][0]} and a {s.info['wall'][1]}."}]


def people_text_rows(s, rel: str) -> list[dict]:
    """Free-text questions about each person of a people-split scene: what they do, named by slot and by shirt,
    their shirt, where they stand, and a description naming everyone."""
    from edgevr.synth import who_phrase

    rows, parts = [], []
    for p in s.info["people"]:
        by_slot, by_shirt = who_phrase(p, "slot"), who_phrase(p, "shirt")
        phrase = PHRASES[p["behaviour"]]
        where = "In the middle." if p["slot"] == "middle" else f"On the {p['slot']}."
        rows += [{"image": rel, "question": f"What is {who} doing?", "answer": phrase[0].upper() + phrase[1:] + "."}
                 for who in (by_slot, by_shirt)]
        rows += [{"image": rel, "question": f"What colour is the shirt of {by_slot}?",
                  "answer": p["shirt"].capitalize() + "."},
                 {"image": rel, "question": f"Where is {by_shirt} standing?", "answer": where}]
        parts.append(f"{by_slot[0].upper()}{by_slot[1:]} wears a {p['shirt']} shirt and {phrase}.")
    return rows + [{"image": rel, "question": DESCRIBE[int(s.id.rsplit("_", 1)[1]) % len(DESCRIBE)],
                    "answer": "A robot stands behind the information desk. " + " ".join(parts)}]


def mcq_answer(label: str, answer: int) -> str:
    """An MCQ answer as the recipe teaches it: what the person does in the model's own words (PHRASES, what the
    short image questions teach), then the matching option's letter: "Waves both arms urgently at the robot (B)".
    edgevr.answers.parse_choice reads the letter."""
    return f"{PHRASES[label][0].upper()}{PHRASES[label][1:]} ({chr(65 + answer)})"


def mcq_text(row: dict) -> dict:
    from edgevr.synth import format_mcq

    return {"image": row["image"], "question": format_mcq(row["question"], row["options"]),
            "answer": mcq_answer(row["label"], row["answer"])}


def letter_batch(bb, rng, n: int):
    """The MCQ's letter step as text, on fresh option draws: the MCQ without its image, answered as mcq_answer, the
    loss on the letter and what follows it only (the behaviour phrase needs the image; the letter needs the phrase
    and the options). Returns (input ids, attention mask, labels)."""
    import torch

    from edgevr.synth import BEHAVIOURS, QUESTIONS, build_mcq, format_mcq

    eos = bb.tokenizer.convert_tokens_to_ids("<|im_end|>")
    rows = []
    for _ in range(n):
        label, side = rng.choice(BEHAVIOURS), rng.choice(("left", "right"))
        options, answer = build_mcq(rng, label, side)
        prompt = bb.encode_text(bb.chat_prompt([{"type": "text", "text": format_mcq(rng.choice(QUESTIONS), options)}]))
        reply = bb.encode_user_text(mcq_answer(label, answer)) + [eos]
        letter = bb.encode_text(chr(65 + answer))
        at = max(i for i, t in enumerate(reply) if [t] == letter)
        rows.append((prompt + reply, len(prompt) + at))
    width = max(len(seq) for seq, _ in rows)
    ids = torch.full((n, width), bb.tokenizer.pad_token_id or 0)
    labels = torch.full((n, width), -100)
    for i, (seq, at) in enumerate(rows):
        ids[i, :len(seq)] = torch.tensor(seq)
        labels[i, at:len(seq)] = torch.tensor(seq[at:])
    return ids, torch.arange(width) < torch.tensor([len(seq) for seq, _ in rows])[:, None], labels


def letter_accuracy(bb, ids, mask, labels) -> float:
    """Teacher-forced: how often the model's most likely next token after the behaviour phrase is the letter."""
    import torch

    was = bb.model.training
    bb.model.eval()
    with torch.no_grad():
        logits = bb.model(input_ids=ids, attention_mask=mask).logits
    bb.model.train(was)
    rows, at = torch.arange(len(ids)), (labels != -100).int().argmax(1)
    return float((logits[rows, at - 1].argmax(-1) == ids[rows, at]).float().mean())


def write_rows(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows), encoding="utf-8")


def write_split(out: Path, name: str, seed: int, n: int, size, variants: int = 0, people: int = 0) -> dict:
    """mcq_NAME.jsonl + text_NAME.jsonl and images/: n default and n hard scenes, interleaved; `variants` more
    MCQ rows per scene with other questions and options; then `people` scenes of the people split (the question
    names one of two or three people)."""
    import random

    from edgevr.synth import QUESTIONS, build_mcq, make_people_sample, make_sample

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
    for i in range(people):
        s = make_people_sample(i, seed, size)
        rel = f"images/{s.id}.png"
        if not (out / rel).is_file():
            s.image.save(out / rel, format="PNG")
        mcq.append(s.row(rel) | {"hard": False})
        text += people_text_rows(s, rel)
    write_rows(out / f"mcq_{name}.jsonl", mcq)
    write_rows(out / f"mcqtext_{name}.jsonl", [mcq_text(r) for r in mcq])
    write_rows(out / f"text_{name}.jsonl", text)
    return {"scenes": 2 * n + people, "mcq_rows": len(mcq), "text_rows": len(text), "synth_seed": seed}


def make_data(out: Path, b: Budget, seed: int) -> dict:
    done = out / "done.json"
    want = {"scenes": b.scenes, "val_scenes": b.val_scenes, "size": list(b.size), "seed": seed, "rows": 7,
            **({"people": b.people} if b.people else {})}
    if done.is_file() and json.loads(done.read_text()).get("want") == want:
        return json.loads(done.read_text())["sizes"]
    log(f"data: rendering {2 * (b.scenes + b.val_scenes)} scenes into {out}")
    sizes = {"train": write_split(out, "train", TRAIN_SEED + seed, b.scenes, b.size, variants=1, people=b.people),
             "val": write_split(out, "val", VAL_SEED + seed, b.val_scenes, b.size,
                                people=b.people * b.val_scenes // max(b.scenes, 1))}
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


# --- stage V: the vision tower, supervised per image token --------------------------------------------------------
POSES = ("wait", "interrupt", "calm_signal", "urgent_signal", "interact_while_waiting", "talking")
WHO = ("none", "visitor", "person", "bystander", "robot")
HEADS = {"who": len(WHO), "pose": len(POSES), "shirt": 10, "accent": 4}
SCENE_HEADS = {"scene_pose": len(POSES), "scene_side": 2}  # stage V2: at every token


def token_targets(info: dict, gh: int, gw: int) -> dict:
    """Per LLM image token (the gh x gw merged grid, raster order): who covers it (the largest share of its cell,
    at least 20%, from render_scene's boxes), and that person's pose and shirt or the robot's light colour
    (-100 where the question does not apply)."""
    import torch

    from edgevr.synth import ACCENT_NAMES, SHIRT_NAMES

    n = gh * gw
    t = {k: torch.full((n,), -100, dtype=torch.long) for k in ("pose", "shirt", "accent")}
    t["who"] = torch.zeros(n, dtype=torch.long)
    if "people" in info:  # the people split: each person's own tokens, never "the asked-about person"
        t["scene_pose"], t["scene_side"] = (torch.full((n,), -100, dtype=torch.long) for _ in range(2))
        boxes = {f"p{j}": p["box"] for j, p in enumerate(info["people"])}
        for k, j in _covering(boxes, gh, gw):
            p = info["people"][int(j[1:])]
            t["who"][k], t["pose"][k] = WHO.index("person"), POSES.index(p["behaviour"])
            t["shirt"][k] = SHIRT_NAMES.index(p["shirt"])
        return t
    t["scene_pose"] = torch.full((n,), POSES.index(info["label"]), dtype=torch.long)
    t["scene_side"] = torch.full((n,), 0 if info["side"] == "left" else 1, dtype=torch.long)
    pose = {"visitor": "talking", "person": info["label"], "bystander": info.get("bystander")}
    shirt = {"visitor": info["visitor_shirt"], "person": info["person_shirt"], "bystander": info.get("bystander_shirt")}
    for k, who in _covering({name: info["boxes"][name] for name in ("person", "bystander", "visitor", "robot")
                             if name in info["boxes"]}, gh, gw):
        t["who"][k] = WHO.index(who)
        if who == "robot":
            t["accent"][k] = ACCENT_NAMES.index(info["robot_accent"])
        else:
            t["pose"][k], t["shirt"][k] = POSES.index(pose[who]), SHIRT_NAMES.index(shirt[who])
    return t


def _covering(boxes: dict, gh: int, gw: int):
    """(token k, box name) for each token of the gh x gw grid that one box covers the largest share of (at least
    20% of the cell; the first box wins a tie)."""
    for k in range(gh * gw):
        r, c = divmod(k, gw)
        best, who = 0.2, None
        for name, (x0, y0, x1, y1) in boxes.items():
            cover = max(0.0, min(x1, (c + 1) / gw) - max(x0, c / gw)) * max(0.0, min(y1, (r + 1) / gh) - max(y0, r / gh))
            if cover * gw * gh > best:
                best, who = cover * gw * gh, name
        if who is not None:
            yield k, who


def vision_batch(bb, seed: int, indices, size, people: bool = False) -> tuple:
    """Scenes rendered on the fly (default and hard alternate; with `people`, every third is a people-split
    scene), preprocessed, with their token targets."""
    import torch

    from edgevr.synth import make_people_sample, make_sample

    images, targets = [], []
    for i in indices:
        s = make_people_sample(i, seed, size) if people and i % 3 == 2 else make_sample(i, seed, size, hard=i % 2 == 1)
        im = bb.preprocess(s.image)
        images.append(im)
        targets.append(token_targets(s.info, im.grid[1] // 2, im.grid[2] // 2))
    return images, {k: torch.cat([t[k] for t in targets]) for k in targets[0]}


def vision_loss(bb, heads, images, targets) -> tuple:
    import torch.nn.functional as F

    feats = bb.encode(images)
    loss, acc = 0.0, {}
    for k, head in heads.items():
        logits, y = head(feats), targets[k]
        m = y != -100
        if not bool(m.any()):  # e.g. no token is mostly robot in a tiny frame
            acc[k] = None
            continue
        loss = loss + F.cross_entropy(logits[m], y[m])
        acc[k] = round(float((logits.argmax(1)[m] == y[m]).float().mean()), 4)
    return loss, acc


def stage_vision(out: Path, tok, b: Budget, seed: int, resume: bool, progress: bool) -> dict:
    """Trains the vision tower and merger alone, from random init, in two phases; linear heads on the merger's
    output, so what the LLM later reads is linearly there.
      V1 (stepsV): for every LLM image token, who is there (visitor, the person the questions ask about, a
          bystander, the robot) and that person's pose and shirt or the robot's lights.
      V2 (stepsV2): V1's heads plus, at every token, the asked-about person's behaviour and side (the full-attention
          block carries them to all tokens), so the LLM can read the answer from any image token.
    Why: learnt only through the LLM's answers, the tower learnt nothing in 900 steps (see stage0); supervised by
    whole-image labels it reached (ad-hoc probes, not kept) 0.36 behaviour accuracy after 400 steps of 32 fresh scenes, per-token targets
    0.56 after 300; after V1 alone the LLM answered what the person is doing right on 0.40 of validation scenes
    while V1's own per-token heads were right on 0.72 (shirt and lights: 1.0), and MCQ accuracy stayed at chance.
    Scenes are rendered on the fly from synth seed TRAIN_SEED+SEED at indices past the stored rows, a new batch
    each step; validation: scenes of VAL_SEED+SEED past the stored ones. Writes OUT/weights/vision.safetensors."""
    import torch

    out.mkdir(parents=True, exist_ok=True)
    bb = new_backbone(b, tok, seed)
    visual = bb.model.model.visual
    torch.manual_seed(seed)
    width = int(bb.config.get_text_config().hidden_size)
    heads = torch.nn.ModuleDict({k: torch.nn.Linear(width, n) for k, n in HEADS.items()})
    val = vision_batch(bb, VAL_SEED + seed, range(b.val_scenes, b.val_scenes + min(200, 4 * b.val_scenes + 4)),
                       b.size, people=b.people > 0)
    summary = {}
    for phase, steps, lr, first in (("V1", b.stepsV, b.lrV, b.scenes + 1000),
                                    ("V2", b.stepsV2, b.lrV2, b.scenes + 1000 + b.stepsV * b.batchV)):
        if not steps:
            continue
        if phase == "V2":
            torch.manual_seed(seed + 2)
            heads.update({k: torch.nn.Linear(width, n) for k, n in SCENE_HEADS.items()})
        done = out / f"{phase}.json"
        if done.is_file():
            from safetensors.torch import load_file

            summary[phase] = json.loads(done.read_text())
            both = torch.nn.ModuleDict({"visual": visual, "heads": heads})
            both.load_state_dict(load_file(str(out / f"checkpoint-{phase}" / "model.safetensors")))
            continue
        summary[phase] = vision_phase(out, phase, bb, heads, val, b, seed, steps, lr, first, resume, progress)
        done.write_text(json.dumps(summary[phase], indent=1) + "\n")
    from safetensors.torch import save_file

    from edgevr.files import atomic_dir

    with atomic_dir(out / "weights") as tmp:
        save_file({k: v.contiguous() for k, v in visual.state_dict().items()}, str(tmp / "vision.safetensors"))
    summary = dict(steps=b.stepsV + b.stepsV2, batch=b.batchV, **summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def vision_phase(out: Path, phase: str, bb, heads, val, b: Budget, seed: int, steps: int, lr: float, first: int,
                 resume: bool, progress: bool) -> dict:
    import torch
    from tqdm import tqdm

    from edgevr.train.metrics import append_metrics, truncate_metrics

    visual = bb.model.model.visual
    both = torch.nn.ModuleDict({"visual": visual, "heads": heads})
    params = list(both.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    warm = max(1, steps // 30)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: (k + 1) / warm if k < warm else 0.5 * (1 + math.cos(math.pi * (k - warm) / max(1, steps - warm))))
    ckpt, metrics = out / f"checkpoint-{phase}", out / f"metrics-{phase}.jsonl"
    start = load_stage0(ckpt, both, opt, sched) if resume and (ckpt / "state.json").is_file() else 0
    if start:
        truncate_metrics(metrics, start)
        log(f"stage {phase}: resuming at step {start}")
    else:
        metrics.unlink(missing_ok=True)
    bar = tqdm(total=steps, initial=start, desc=f"stage {phase} (vision)", disable=not progress, dynamic_ncols=True)
    t0, every = time.time(), max(1, steps // 10)

    def validate(step):
        visual.eval()
        with torch.no_grad():
            loss, acc = vision_loss(bb, heads, *val)
        visual.train()
        row = dict(step=step, val_loss=round(float(loss), 4), **{f"val_acc_{k}": v for k, v in acc.items()})
        append_metrics(metrics, row)
        return row

    visual.train()
    row = {}
    for step in range(start, steps):
        images, targets = vision_batch(bb, TRAIN_SEED + seed, range(first + step * b.batchV,
                                                                   first + (step + 1) * b.batchV), b.size,
                                       people=b.people > 0)
        loss, acc = vision_loss(bb, heads, images, targets)
        loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
        cur = sched.get_last_lr()[0]
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        append_metrics(metrics, dict(step=step + 1, loss=round(float(loss.detach()), 4), lr=cur, grad_norm=grad_norm,
                                     **{f"acc_{k}": v for k, v in acc.items()}, time_s=round(time.time() - t0, 2)))
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}", refresh=False)
        bar.update(1)
        if (step + 1) % every == 0 or step + 1 == steps:
            row = validate(step + 1)
            if not progress:
                log(f"stage {phase}: step {step + 1}/{steps} " + " ".join(f"{k} {v}" for k, v in row.items()
                                                                           if k != "step")
                    + f" ({time.time() - t0:.0f} s)")
        if (step + 1) % b.save_every == 0 or step + 1 == steps:
            save_stage0(ckpt, both, opt, sched, step + 1)
    bar.close()
    return dict(steps=steps, lr=lr, wall_s=round(time.time() - t0, 1), **(row or validate(steps)))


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
    from edgevr.backbones.load import build_config, build_image_processor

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


class RandomHint:
    """Stage 0's stand-in for a trained reasoner (issue 27): a random direction per patch at s x `norm` (the mean
    patch-embedding norm), s ~ U(0, 1) per image, so the backbone has seen a second image span whose encoding a
    hint moved, not only the image twice. Duck-types the reasoner's hint/add_hint (z is not read)."""

    def __init__(self, norm: float, width: int, seed: int):
        import torch

        self.norm, self.width, self.gen = norm, width, torch.Generator().manual_seed(seed)

    def hint(self, z, patch_token, patch_slot):
        import torch

        h = torch.randn(len(patch_token), self.width, generator=self.gen)
        return h / h.norm(dim=-1, keepdim=True) * (float(torch.rand((), generator=self.gen)) * self.norm)

    def add_hint(self, z, patch_embeds, patch_token, patch_slot):
        return (patch_embeds.float() + self.hint(z, patch_token, patch_slot)).to(patch_embeds.dtype)


def patch_norm(bb, image) -> tuple[float, int]:
    """(mean patch-embedding norm, vision width) of one preprocessed image."""
    import torch

    seen = []
    with torch.no_grad(), bb.hinted(lambda pe: seen.append(pe.detach().float()) or pe):
        bb.encode([image])
    return float(seen[0].norm(dim=-1).mean()), seen[0].shape[-1]


def layout_rows(bb, ex, idx, kind: str, hint_seed: int, norm: dict):
    """(images, plans, answers, hint) of Examples rows idx in one layout: "plain" (the plain model's sequence),
    "dup" (pass 2 with the image twice) or "hint" (pass 2 with the second span re-encoded with a RandomHint; hint is
    None otherwise). norm caches the patch-embedding norm (the patch embedding is frozen)."""
    from edgevr.train.data import duplicate_plan

    images, plans, answers = ex.batch(idx, plain=kind == "plain")
    if kind == "dup":
        return images, [duplicate_plan(q) for q in plans], answers, None
    if kind == "hint":
        if "nw" not in norm:
            norm["nw"] = patch_norm(bb, ex.get(idx[0])[0])
        return images, [replace(q, self_hint=True) for q in plans], answers, RandomHint(
            *norm["nw"], seed=hint_seed)
    return images, plans, answers, None


def train_config(**kw):
    from edgevr.train import TrainConfig

    return TrainConfig(image_height=0, max_answer_tokens=96, **kw)


def stage0_examples(bb, data: Path):
    """(image_first examples, prompt_first examples) over the same training rows (MCQ and text)."""
    from edgevr.datasets import read_train_files
    from edgevr.train import Examples

    records = read_train_files([data / "mcqtext_train.jsonl", data / "text_train.jsonl"]).records
    return tuple(Examples(bb, records, train_config(order=o), cache=64) for o in ("image_first", "prompt_first"))


def save_stage0(path: Path, module, opt, sched, step: int) -> None:
    from safetensors.torch import save_file

    from edgevr.files import atomic_dir, write_json
    from edgevr.train.checkpoint import optimizer_to_files, rng_state

    with atomic_dir(path) as tmp:
        save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(tmp / "model.safetensors"))
        ot, om = optimizer_to_files(opt)
        save_file({k: v.contiguous() for k, v in ot.items()}, str(tmp / "optimizer.safetensors"))
        write_json(tmp / "optimizer.json", om)
        rt, rm = rng_state()
        save_file({k: v.contiguous() for k, v in rt.items()}, str(tmp / "rng.safetensors"))
        write_json(tmp / "rng.json", rm)
        write_json(tmp / "state.json", {"step": step, "scheduler": sched.state_dict()})


def load_stage0(path: Path, module, opt, sched) -> int:
    from safetensors.torch import load_file

    from edgevr.train.checkpoint import optimizer_from_files, set_rng_state

    module.load_state_dict(load_file(str(path / "model.safetensors")))
    opt.load_state_dict(optimizer_from_files(load_file(str(path / "optimizer.safetensors")),
                                             json.loads((path / "optimizer.json").read_text())))
    state = json.loads((path / "state.json").read_text())
    sched.load_state_dict(state["scheduler"])
    set_rng_state(load_file(str(path / "rng.safetensors")), json.loads((path / "rng.json").read_text()))
    return int(state["step"])


def stage0(out: Path, data: Path, tok, b: Budget, seed: int, resume: bool, stop_after: int, progress: bool,
           vision: Path | None = None) -> dict:
    """Trains the backbone; returns its summary. Three of every four samples are image_first. With `vision` (stage
    V's weights) the tower starts from them and only its merger trains with the LLM (the patch embedding and
    blocks stay as stage V left them).
    The image features' RMS is logged (feature_rms). History, without stage V (earlier commits of this recipe):
    trained jointly from scratch, the LLM learnt the text and pushed the image features to a large constant (norm
    1.5 -> 420 in 800 steps, no behaviour learnt); a penalty on the features' mean square kept their scale, but the
    LLM still ignored the image (loss with shuffled images equal after 400 steps).
    The letter phases: after steps0 the model named the behaviour but wrote one letter for every MCQ, and neither
    longer MCQ training nor the letter step with the behaviour in the question moved it. The letter step as text
    alone (L1, letter_batch) forms after a plateau (a probe from the stage-0 weights: chance until ~400 steps, 0.87
    after 900), but leaves the model unable to name the behaviour; L2 brings the image MCQ rows back beside it, and
    L3 the free-text rows (after L2 the model ended every answer with a letter: "Green (B)").
    The pass-2 layout: in L3, pass2_share of the image rows are the loop's pass-2 sequence with the original image in
    both spans (duplicate_plan, what the untrained loop sees). Without them the second image was out of distribution:
    the untrained loop lost ~0.23 MCQ accuracy against the plain model (run 10); a probe of L3 with half its rows so
    laid out, from run 10's weights, moved it from 0.65 (100 validation rows) to 0.75 (300 rows; plain 0.82 -> 0.77).
    A quarter of the image rows so laid out from the main phase on (run 11) kept the letter step from forming (letter
    accuracy 0.63 after L2 where the shipped run 11 has 1.00; MCQ 0.50, pass-2 layout 0.44). Run 11, L3 only: plain
    0.76, pass-2 layout 0.66 (300 rows)."""
    import random

    import torch
    from tqdm import tqdm

    from edgevr.loop import two_pass_loss
    from edgevr.train.data import global_batch
    from edgevr.train.metrics import append_metrics, eval_loss, mcq_accuracy, truncate_metrics

    out.mkdir(parents=True, exist_ok=True)
    bb = new_backbone(b, tok, seed)
    if vision is not None:
        from safetensors.torch import load_file

        visual = bb.model.model.visual
        visual.load_state_dict(load_file(str(vision)))
        for name, prm in visual.named_parameters():
            prm.requires_grad_(name.startswith("merger."))
    bb.model.train()
    params = [prm for prm in bb.model.parameters() if prm.requires_grad]
    first, second = stage0_examples(bb, data)
    n = len(first)
    n_mcq = len((data / "mcq_train.jsonl").read_text().splitlines())  # the MCQ rows come first, then the text rows
    # the first phase's rows: short answers only the image gives (a description's ~60 predictable tokens would
    # outweigh the one token that decides "what is the person doing" in a per-token loss)
    text = [json.loads(x) for x in (data / "text_train.jsonl").read_text().splitlines()]
    short = [n_mcq + i for i, r in enumerate(text) if len(r["answer"]) <= 48 and "wall" not in r["question"]]
    opt = torch.optim.AdamW(params, lr=b.lr0, betas=(0.9, 0.95), weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, b))
    ckpt, metrics = out / "checkpoint", out / "metrics.jsonl"
    start = load_stage0(ckpt, bb.model, opt, sched) if resume and (ckpt / "state.json").is_file() else 0
    if start:
        truncate_metrics(metrics, start)
        log(f"stage 0: resuming at step {start}")
    else:
        metrics.unlink(missing_ok=True)
        torch.manual_seed(seed)
    total = b.total0
    feats = []
    hook = bb.model.model.visual.merger.register_forward_hook(lambda mod, args, o: feats.append(o))
    val_letters = letter_batch(bb, random.Random(f"edgevr-mini-letter-val:{seed}"), 64)
    bar = tqdm(total=total, initial=start, desc="stage 0 (backbone)", disable=not progress, dynamic_ncols=True)
    t0, every, row, norm = time.time(), max(1, total // 20), {}, {}
    phase_ends = {b.steps0, b.steps0 + b.stepsL, b.steps0 + b.stepsL + b.stepsL2} - {total}  # validation after each
    for step in range(start, total):
        # (rows, share of the batch): the short image questions alone, then 3/4 MCQ and 1/4 free text, then the
        # letter phases: letter_batch's text rows alone (L1), then beside image MCQ rows (L2), then MCQ and free text
        if step < b.image_only0:
            pools = [(short, b.batch0)]
        elif step < b.steps0:
            pools = [(range(n_mcq), 3 * b.batch0 // 4), (range(n_mcq, n), b.batch0 - 3 * b.batch0 // 4)]
        elif step < b.steps0 + b.stepsL:
            pools = []
        elif step < b.steps0 + b.stepsL + b.stepsL2:
            pools = [(range(n_mcq), b.imagesL2)]
        else:
            pools = [(range(n_mcq), b.batch0 // 2), (range(n_mcq, n), b.batch0 - b.batch0 // 2)]
        # a pass-2 row is the image twice ("dup") or, with b.random_hint, half of them a second span re-encoded
        # with a random hint ("hint": RandomHint, no pass 1)
        parts = {(ex, kind): [] for ex in (first, second) for kind in ("plain", "dup", "hint")}
        share = b.pass2_share if step >= b.steps0 + b.stepsL + b.stepsL2 else (
            b.pass2_share0 if step >= b.image_only0 else 0.0)
        for p, (rows, size) in enumerate(pools):
            m = len(rows)
            for j, k in enumerate(global_batch(step, 4 * m, size, seed + p)):  # 3 of 4 image first
                draw = random.Random(f"edgevr-mini-pass2:{seed}:{step}:{p}:{j}")
                kind = "plain" if draw.random() >= share else (
                    "hint" if b.random_hint and draw.random() < 0.5 else "dup")
                parts[(second if k >= 3 * m else first, kind)].append(rows[k % m])
        tokens = sum(ex.n_tokens(i) for (ex, _), idx in parts.items() for i in idx)
        loss_sum, square = 0.0, torch.zeros(())
        for (ex, kind), idx in parts.items():
            if idx:
                # a RandomHint per step: the same on --resume
                images, plans, answers, hint = layout_rows(bb, ex, idx, kind, seed * 100003 + step, norm)
                feats.clear()
                loss, _ = two_pass_loss(bb, hint, images, plans, answers, reduction="sum", train_encoder=True)
                square = torch.cat(feats).float().pow(2).mean()
                (loss / tokens).backward()
                loss_sum += float(loss.detach())
        letter = {}
        if b.steps0 <= step < b.steps0 + b.stepsL + b.stepsL2:  # own mean: ~3 target tokens a row, not ~16
            rng = random.Random(f"edgevr-mini-letter:{seed}:{step}")
            ids, mask, labels = letter_batch(bb, rng, b.lettersL if step < b.steps0 + b.stepsL else b.lettersL // 2)
            loss = bb.model(input_ids=ids, attention_mask=mask, labels=labels).loss
            loss.backward()
            letter = dict(letter_loss=round(float(loss.detach()), 4))
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
        lr = sched.get_last_lr()[0]
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        image = dict(loss=loss_sum / tokens, feature_rms=round(float(square.detach()) ** 0.5, 4)) if tokens else {}
        row = dict(step=step + 1, **image, **letter, lr=lr, grad_norm=grad_norm, tokens=tokens,
                   pass2_rows=sum(len(idx) for (_, kind), idx in parts.items() if kind != "plain"),
                   **({"hint_rows": sum(len(idx) for (_, kind), idx in parts.items() if kind == "hint")}
                      if b.random_hint else {}),
                   time_s=round(time.time() - t0, 2))
        append_metrics(metrics, row)
        shown = row.get("loss", row.get("letter_loss"))
        bar.set_postfix(loss=f"{shown:.3f}", refresh=False)
        bar.update(1)
        if not progress and ((step + 1) % every == 0 or step + 1 == total):
            log(f"stage 0: step {step + 1}/{total} loss {shown:.4f} lr {lr:.2e} ({row['time_s']:.0f} s)")
        if (step + 1) % b.save_every == 0 or step + 1 == total or step + 1 == stop_after:
            save_stage0(ckpt, bb.model, opt, sched, step + 1)
        if step + 1 in phase_ends:
            acc = mcq_accuracy(bb, None, str(data / "mcq_val.jsonl"), b.val_rows // 3, 0, mode="baseline",
                               max_new_tokens=MCQ_TOKENS)
            feats.clear()
            extra = dict(val_letter_acc=letter_accuracy(bb, *val_letters)) if step >= b.steps0 else {}
            append_metrics(metrics, dict(step=step + 1, val_mcq_acc_baseline=acc, val_rows=b.val_rows // 3, **extra))
            log(f"stage 0: step {step + 1}: validation MCQ accuracy {acc:.3f} ({b.val_rows // 3} rows) {extra}")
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
    from edgevr.reasoner import VisualReasoner
    from edgevr.train import Examples

    val = read_train_files([data / "mcqtext_val.jsonl"]).records[:b.val_rows]
    vex = Examples(bb, val, train_config(), cache=64)
    summary = dict(steps=total, wall_s=round(time.time() - t0, 1), final_loss=row.get("loss"),
                   val_loss_plain=eval_loss(bb, None, vex, batch_size=8, plain=True),
                   val_mcq_acc_baseline=mcq_accuracy(bb, None, str(data / "mcq_val.jsonl"), b.val_rows, 0,
                                                     mode="baseline", max_new_tokens=MCQ_TOKENS),
                   val_mcq_acc_pass2_layout=mcq_accuracy(bb, VisualReasoner.for_backbone(bb, order="image_first"),
                                                         str(data / "mcq_val.jsonl"), b.val_rows, 0, mode="loop",
                                                         max_new_tokens=MCQ_TOKENS))
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def save_checkpoint_dir(bb, path: Path) -> None:
    """The backbone as an fp16 checkpoint directory (config, safetensors, tokenizer, preprocessor config)."""
    from edgevr.backbones import save_backbone

    save_backbone(bb, path, dtype="fp16")


# --- stage 1: the reasoner, by `edgevr train` -------------------------------------------------------------------------
def stage1(out: Path, data: Path, model_dir: Path, b: Budget, seed: int, order: str, steps: int, resume: bool,
           progress: bool, no_mlp: bool = False) -> dict:
    from edgevr.train import train

    if (out / "summary.json").is_file() and (out / "reasoner" / "reasoner.json").is_file():
        return json.loads((out / "summary.json").read_text())
    rows, val = stage1_files(data, b)
    cfg = train_config(model=str(model_dir), data=str(rows), val_data=str(val), out=str(out), stage=1, lr=b.lr1,
                       steps=steps, batch_size=b.batch1,
                       warmup=0.05, order=order, no_mlp=no_mlp, seed=seed, save_every=b.save_every, keep=1,
                       resume=resume and (out / "checkpoints").is_dir(), progress=progress)
    log(f"stage 1 ({order}{', no MLP' if no_mlp else ''}): {steps} steps of the reasoner on {b.stage1_rows} MCQ rows")
    return train(cfg)


def stage1_files(data: Path, b: Budget) -> tuple[Path, Path]:
    """The reasoner's training rows (the first stage1_rows MCQ rows) and validation rows, beside their images."""
    files = []
    for name, n in (("train", b.stage1_rows), ("val", b.val_rows)):
        f = data / f"mcqtext_{name}_head{n}.jsonl"
        f.write_text("".join(r + "\n" for r in (data / f"mcqtext_{name}.jsonl").read_text().splitlines()[:n]))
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


def read_walls(out: Path) -> dict:
    f = out / "walls.json"
    return json.loads(f.read_text()) if f.is_file() else {}


def add_wall(out: Path, key: str, seconds: float) -> None:
    """Adds a stage's wall to OUT/walls.json: each stage's time summed over the invocations that ran it (a resumed
    run keeps what the earlier ones spent)."""
    walls = read_walls(out)
    walls[key] = round(walls.get(key, 0.0) + seconds, 1)
    (out / "walls.json").write_text(json.dumps(walls, indent=1) + "\n")


def wall_summary(out: Path, this_invocation: float) -> dict:
    walls = read_walls(out)
    return walls | {"total_s": round(sum(walls.values()), 1), "this_invocation_s": round(this_invocation, 1)}


def size_mb(d: Path) -> float:
    return round(sum(f.stat().st_size for f in d.rglob("*") if f.is_file()) / 1e6, 2)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--seed", type=int, default=0, help="model init, data order and the training scenes (0-99)")
    p.add_argument("--budget", default="v2", choices=sorted(BUDGETS),
                   help="v2: the shipped model's (the people split, 40 %% of the image rows in the pass-2 layout); "
                        "full: the previous shipped model's (run 11)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--stop-after", type=int, default=0, help="stop stage 0 after this step (checkpointed)")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (2: both cores of the idle 2-core "
                   "box, 1.4x one thread's stage-0 steps; on a box shared with other work use 1: there one thread ran "
                   "a step in 2.6 s where two took 10 s, OpenMP threads spin against other processes)")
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
        t, fresh = time.time(), not (out / "tokenizer").is_dir()
        sizes = make_data(out / "data", b, args.seed)
        tok = make_tokenizer(out / "data", out / "tokenizer", b.vocab)
        if fresh:
            add_wall(out, "data_tokenizer_s", time.time() - t)
        t = time.time()
        sv_dir, vision = out / "stageV", None
        if b.stepsV:
            if (sv_dir / "summary.json").is_file() and (sv_dir / "weights" / "vision.safetensors").is_file() and \
                    json.loads((sv_dir / "summary.json").read_text()).get("steps") == b.stepsV + b.stepsV2:
                sv = json.loads((sv_dir / "summary.json").read_text())
            else:
                sv = stage_vision(sv_dir, tok, b, args.seed, args.resume, progress)
                add_wall(out, "stageV_s", time.time() - t)
            vision = sv_dir / "weights" / "vision.safetensors"
            log(f"stage V: {json.dumps(sv)}")
            t = time.time()
        s0_dir = out / "stage0"
        if (s0_dir / "summary.json").is_file() and (s0_dir / "model" / "config.json").is_file():
            s0 = json.loads((s0_dir / "summary.json").read_text())
        else:
            s0 = stage0(s0_dir, out / "data", tok, b, args.seed, args.resume, args.stop_after, progress, vision)
            add_wall(out, "stage0_s", time.time() - t)
            if not s0:
                return 0
        log(f"stage 0: {json.dumps(s0)}")
        model_dir, reasoners, s1, untrained = s0_dir / "model", {}, {}, {}
        ablation_steps = b.steps1_ablations or b.steps1
        for order, sub, steps, no_mlp in (("image_first", "reasoner", b.steps1, False),
                                          ("prompt_first", "reasoner-prompt_first", ablation_steps, False),
                                          ("image_first", "reasoner-no_mlp", ablation_steps, True)):
            t, key = time.time(), sub.replace("reasoner-", "") if no_mlp else order
            run = out / ("stage1" if sub == "reasoner" else f"stage1-{sub.replace('reasoner-', '')}")
            ran = not (run / "summary.json").is_file()
            summary = stage1(run, out / "data", model_dir, b, args.seed, order, steps, args.resume, progress, no_mlp)
            if order not in untrained:  # the zero unmerger adds no hint, with or without the MLP
                untrained[order] = untrained_val_loss(model_dir, stage1_files(out / "data", b)[1], b, order)
            summary["val_loss_untrained_loop"] = untrained[order]
            if ran:
                add_wall(out, f"stage1_{key}_s", time.time() - t)
            reasoners[sub] = run / "reasoner"
            s1[key] = {k: summary.get(k) for k in ("steps", "val_loss", "val_loss_untrained_loop", "global_batch")}
            log(f"stage 1 ({key}): {json.dumps(s1[key])}")
        training = {"model": NAME, "recipe": "training/mini/train.py", "command": " ".join(
            ["python", "training/mini/train.py", *(argv if argv is not None else sys.argv[1:])]),
            **commit, "seed": args.seed, "budget": args.budget, "settings": asdict(b) | {"size": list(b.size)},
            "data": {"train_synth_seed": TRAIN_SEED + args.seed, "val_synth_seed": VAL_SEED + args.seed,
                     "test_synth_seed_reserved": TEST_SEED, **sizes},
            "stageV": sv if b.stepsV else None, "stage0": s0, "stage1": s1, "wall_s": wall_summary(out, time.time() - t_start),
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
