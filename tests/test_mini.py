"""The shipped mini-social model (edgevr/models/mini-social), its recipe (training/mini/train.py, tiny budget) and
the harder synthetic split (edgevr.synth --hard)."""

import importlib.util
import io
import json
import sys
from pathlib import Path

import pytest

from edgevr.errors import EdgevrError

ROOT = Path(__file__).resolve().parents[1]


def recipe():
    if "mini_recipe" not in sys.modules:
        spec = importlib.util.spec_from_file_location("mini_recipe", ROOT / "training" / "mini" / "train.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules["mini_recipe"] = mod
        spec.loader.exec_module(mod)
    return sys.modules["mini_recipe"]


def png(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def test_hard_split_is_deterministic_harder_and_leaves_the_default_alone():
    from edgevr.synth import generate

    a, b = generate(5, 3, (128, 72), hard=True), generate(5, 3, (128, 72), hard=True)
    plain = generate(5, 3, (128, 72))
    assert [png(s.image) for s in a] == [png(s.image) for s in b]
    assert all(png(x.image) != png(y.image) for x, y in zip(a, plain))
    assert all(s.id.startswith("h3_") for s in a) and all(s.id.startswith("s3_") for s in plain)
    assert all("bystander" in s.info and "occluded" in s.info for s in a)
    assert all("bystander" not in s.info for s in plain)
    assert {s.info["label"] for s in a} == {s.label for s in a}


def test_hard_flag_of_data_synth(tmp_path, capsys):
    from edgevr.cli import main

    assert main(["data", "synth", "--out", str(tmp_path / "h"), "--n", "10", "--size", "64x36", "--hard"]) == 0
    rows = [json.loads(x) for x in (tmp_path / "h" / "train.jsonl").read_text().splitlines()]
    assert len(rows) == 8 and all(Path(r["image"]).name.startswith("h0_") for r in rows)


def test_recipe_tiny_budget_runs_resumes_and_learns(tmp_path, monkeypatch):
    r = recipe()
    out = tmp_path / "run"
    assert r.main(["--out", str(out), "--budget", "tiny", "--stop-after", "4"]) == 0
    assert json.loads((out / "stage0" / "checkpoint" / "state.json").read_text())["step"] == 4
    assert not (out / "stage0" / "model").exists() and not (out / "mini-social").exists()
    assert r.main(["--out", str(out), "--budget", "tiny", "--resume"]) == 0
    rows = [json.loads(x) for x in (out / "stage0" / "metrics.jsonl").read_text().splitlines()]
    losses = [x["loss"] for x in rows if "loss" in x]
    steps = [x for x in rows if "lr" in x]  # 8 steps, then the letter phases: text alone, beside images, without
    assert [x["step"] for x in steps] == list(range(1, 15))
    assert [x["step"] for x in steps if "letter_loss" in x] == [9, 10, 11, 12]
    assert [x["step"] for x in steps if "loss" in x] == [1, 2, 3, 4, 5, 6, 7, 8, 11, 12, 13, 14]
    assert sum(losses[-2:]) < sum(losses[:2])
    # the image rows in the loop's pass-2 layout (the image twice): pass2_share0 of the main phase's and L2's,
    # pass2_share of L3's; never the first image-only steps (and L1 has no image rows)
    assert all(x["pass2_rows"] == 0 for x in steps if x["step"] <= 2 or 9 <= x["step"] <= 10)
    assert sum(x["pass2_rows"] for x in steps if 3 <= x["step"] <= 8) > 0
    assert sum(x["pass2_rows"] for x in steps if x["step"] > 12) > 0
    # random_hint: some of those rows re-encode the second span with a random hint, the others are the image twice
    assert 0 < sum(x["hint_rows"] for x in steps) < sum(x["pass2_rows"] for x in steps)
    data = out / "data"  # the people split is in the data: MCQ rows about one of several people, per-person text
    people = [json.loads(x) for x in (data / "mcq_train.jsonl").read_text().splitlines() if '"who"' in x]
    assert len(people) == 3 and all(len(r["people"]) >= 2 for r in people)
    assert sum(r["image"].startswith("images/p") for r in map(json.loads, (data / "text_train.jsonl").read_text()
                                                                  .splitlines())) >= 3 * 2 * 4
    assert [x["step"] for x in rows if "val_mcq_acc_baseline" in x] == [8, 10, 12]  # after the main phase, L1, L2
    shipped = out / "mini-social"
    training = json.loads((shipped / "TRAINING.json").read_text())
    assert training["seed"] == 0 and training["stage0"]["steps"] == 14 and training["data"]["train"]["scenes"] == 12 + 3
    assert {k: v["steps"] for k, v in training["stage1"].items()} == {"image_first": 3, "prompt_first": 2, "no_mlp": 2}
    walls = training["wall_s"]  # every stage's wall, the stopped and the resumed invocation of stage 0 summed
    stages = {"data_tokenizer_s", "stageV_s", "stage0_s", "stage1_image_first_s", "stage1_prompt_first_s",
              "stage1_no_mlp_s"}
    assert set(walls) == stages | {"total_s", "this_invocation_s"}
    assert walls["total_s"] == pytest.approx(sum(walls[k] for k in stages), abs=0.2)
    assert walls["this_invocation_s"] < walls["total_s"]
    assert 0 <= training["stage0"]["val_mcq_acc_pass2_layout"] <= 1
    for phase, steps in (("V1", 4), ("V2", 2)):
        vision = [json.loads(x) for x in (out / "stageV" / f"metrics-{phase}.jsonl").read_text().splitlines()]
        assert [x["step"] for x in vision if "loss" in x] == list(range(1, steps + 1))
    assert training["stageV"]["steps"] == 6 and "val_acc_scene_pose" in training["stageV"]["V2"]
    # stage 0 starts from stage V's tower and trains only its merger: the blocks are stage V's, byte for byte
    from safetensors.torch import load_file

    tower = load_file(str(out / "stageV" / "weights" / "vision.safetensors"))
    model = load_file(str(shipped / "model.safetensors"))
    block = next(k for k in tower if k.startswith("blocks.") and k.endswith("weight"))
    merger = next(k for k in tower if k.startswith("merger.") and k.endswith("weight") and tower[k].dim() == 2)
    full = next(k for k in model if k.endswith("visual." + block))
    assert (model[full].float() == tower[block].half().float()).all()
    assert not (model[full.replace(block, merger)].float() == tower[merger].half().float()).all()
    # the packaged directory is a checkpoint the strict loader accepts, with the reasoners edgevr train wrote
    from edgevr.backbones import load_backbone
    from edgevr.reasoner import resolve_reasoner

    bb = load_backbone(str(shipped))
    assert resolve_reasoner(str(shipped / "reasoner"), bb, order="image_first").cfg.order == "image_first"
    assert resolve_reasoner(str(shipped / "reasoner-prompt_first"), bb, order="prompt_first").cfg.order == \
        "prompt_first"
    with pytest.raises(EdgevrError, match="is a checkpoint"):
        resolve_reasoner("auto", bb)
    # installed as the shipped model, it loads by name and `auto` is its own trained reasoner for each order
    from edgevr import presets

    monkeypatch.setattr(presets, "MODELS_DIR", out)
    bb = load_backbone("mini-social")
    assert bb.name == "mini-social" and bb.vocab == len(bb.tokenizer)
    own = resolve_reasoner("auto", bb, no_mlp=False, order="image_first")
    assert own.cfg.order == "image_first"
    assert float(own.unmerge.weight.detach().abs().sum()) > 0  # trained: not the zero-initialised unmerger
    assert resolve_reasoner("auto", bb, order="prompt_first").cfg.order == "prompt_first"
    # the no-MLP ablation's `auto` is the shipped reasoner trained without the MLP (edgevr train --no-mlp)
    plain = resolve_reasoner("auto", bb, no_mlp=True)
    assert plain.cfg.no_mlp and float(plain.unmerge.weight.detach().abs().sum()) > 0
    with pytest.raises(EdgevrError, match="gated MLP"):
        resolve_reasoner(str(shipped / "reasoner"), bb, no_mlp=True)
    with pytest.raises(EdgevrError, match="no-MLP reasoner for order prompt_first"):
        resolve_reasoner("auto", bb, no_mlp=True, order="prompt_first")
    # the tokenizer is the recipe's own BPE with the Qwen special tokens and chat template
    tok = bb.tokenizer
    assert len(tok) <= r.BUDGETS["tiny"].vocab
    assert all(tok.convert_tokens_to_ids(t) == i for i, t in enumerate(
        ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
         "<|video_pad|>"]))
    assert "<|vision_start|><|image_pad|><|vision_end|>" in bb.chat_prompt([{"type": "image"}, {"type": "text",
                                                                                                   "text": "Q"}])


def test_tokenizer_is_deterministic(tmp_path):
    r = recipe()
    data = tmp_path / "data"
    r.make_data(data, r.BUDGETS["tiny"], 0)
    a = r.make_tokenizer(data, tmp_path / "a", 320)
    b = r.make_tokenizer(data, tmp_path / "b", 320)
    assert (tmp_path / "a" / "tokenizer.json").read_bytes() == (tmp_path / "b" / "tokenizer.json").read_bytes()
    assert len(a) == len(b) > 263  # merges beyond the 256 bytes and 7 special tokens


def test_missing_shipped_model_is_one_line(monkeypatch, tmp_path):
    from edgevr import presets
    from edgevr.backbones.load import load_checkpoint

    monkeypatch.setattr(presets, "MODELS_DIR", tmp_path)
    with pytest.raises(EdgevrError, match="not part of this install"):
        load_checkpoint("mini-social")


def test_vision_targets_name_who_covers_each_image_token():
    """Stage V's per-token targets come from the boxes render_scene reports; the person asked about wins ties."""
    from edgevr.synth import ACCENT_NAMES, SHIRT_NAMES, make_sample

    r = recipe()
    s = make_sample(3, 5, (320, 180), hard=True)
    boxes = s.info["boxes"]
    assert set(boxes) == {"visitor", "person", "robot", "bystander"}
    assert all(0 <= b[0] < b[2] <= 1 and 0 <= b[1] < b[3] <= 1 for b in boxes.values())
    assert (boxes["person"][0] > 0.5) == (s.side == "right")
    t = r.token_targets(s.info, 5, 9)
    who = [r.WHO[k] for k in t["who"].tolist()]
    assert {"person", "visitor", "robot", "bystander", "none"} <= set(who)
    for k, w in enumerate(who):
        has_pose = int(t["pose"][k]) != -100
        assert has_pose == (w in ("person", "visitor", "bystander")) == (int(t["shirt"][k]) != -100)
        assert (int(t["accent"][k]) != -100) == (w == "robot")
        if w == "person":
            assert r.POSES[int(t["pose"][k])] == s.label
            assert SHIRT_NAMES[int(t["shirt"][k])] == s.info["person_shirt"]
        if w == "visitor":
            assert r.POSES[int(t["pose"][k])] == "talking"
        if w == "robot":
            assert ACCENT_NAMES[int(t["accent"][k])] == s.info["robot_accent"]
    # a token in the person's box column and rows is theirs; the top-left corner is the wall
    x0, y0, x1, y1 = boxes["person"]
    c, row = int((x0 + x1) / 2 * 9), int((y0 + 2 * y1) / 3 * 5)
    assert who[row * 9 + c] == "person" and who[0] == "none"


def test_letter_rows_teach_the_letter_of_the_option_that_matches_the_phrase(tmp_path):
    """Stage 0's letter phase: the MCQ as text, no image; only the answer's letter and what follows carry loss, and
    the letter is the option whose caption shows the behaviour the answer's phrase names."""
    import random

    from edgevr.answers import parse_choice
    from edgevr.backbones import load_backbone
    from edgevr.presets import shipped_dir
    from edgevr.synth import CAPTIONS

    r = recipe()
    bb = load_backbone(str(shipped_dir("mini-social")))
    ids, mask, labels = r.letter_batch(bb, random.Random(0), 6)
    assert ids.shape == labels.shape == mask.shape and int(mask.sum()) < mask.numel()  # padded to the longest
    for row, m, lab in zip(ids.tolist(), mask.tolist(), labels.tolist()):
        seq = row[:sum(m)]
        assert bb.image_token_id not in seq
        at = next(i for i, x in enumerate(lab) if x != -100)
        assert lab[at:len(seq)] == seq[at:] and all(x == -100 for x in lab[len(seq):])
        text = bb.tokenizer.decode(seq)
        prompt, reply = text.split("<|im_start|>assistant")
        letter = bb.tokenizer.decode(seq[at:at + 1])
        assert bb.tokenizer.decode(seq[at:]).startswith(f"{letter})") and letter in "ABCD"
        phrase = reply.strip().split(" (")[0].lower()
        label = next(k for k, v in r.PHRASES.items() if v == phrase)
        option = next(line[3:] for line in prompt.splitlines() if line.startswith(f"{letter}) "))
        assert any(option == c.format(side=side) for c in CAPTIONS[label] for side in ("left", "right"))
        assert parse_choice(reply.replace("<|im_end|>", "").strip(), ["a", "b", "c", "d"]) == "ABCD".index(letter)


def test_no_mlp_flag_trains_the_unmerger_alone(tmp_path):
    """edgevr train --no-mlp writes a reasoner the no_mlp ablation accepts; its MLP weights stay at their init."""
    from edgevr.cli import main
    from edgevr.reasoner import load_reasoner

    out = tmp_path / "r"
    assert main(["train", "--model", "tiny-qwen2.5-vl", "--data", "synthetic", "--synth-n", "10", "--synth-size",
                 "64x36", "--steps", "2", "--batch-size", "2", "--lr", "1e-2", "--no-mlp", "--out", str(out),
                 "--image-height", "0"]) == 0
    r = load_reasoner(str(out / "reasoner"))
    assert r.cfg.no_mlp and float(r.unmerge.weight.abs().sum()) > 0
    import torch

    z = torch.randn(3, r.cfg.llm_width)
    assert torch.equal(r.tokens(z), z)  # no gated MLP between the LLM states and the unmerger


def test_duplicate_plan_is_the_duplicate_image_ablations_plan():
    from edgevr.backbones import load_backbone
    from edgevr.sequence import build_plan
    from edgevr.train.data import duplicate_plan

    bb = load_backbone("tiny-qwen2.5-vl")

    class Img:
        n_tokens = 6

    for order in ("image_first", "prompt_first"):
        for k in (1, 2):
            loop = build_plan(bb, "Who waits?", [Img()] * k, order=order)
            assert duplicate_plan(loop) == build_plan(bb, "Who waits?", [Img()] * k, order=order,
                                                      ablation="duplicate_image")


def test_bench_mini_tasks_writes_both_tables(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_mini_tasks", ROOT / "benchmarks" / "bench_mini_tasks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "results" / "tasks.json"
    assert mod.main(["--model", "tiny-qwen2.5-vl", "--sequences", "2", "--episodes", "1", "--max-steps", "2",
                     "--plain-adapter", "tiny-qwen2.5-vl", "--out", str(tmp_path / "runs"), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert [r["row"] for r in report["mementos"]["rows"]] == ["plain-image_first", "duplicate_image",
                                                            "loop-image_first", "plain_adapter"]
    same = report["mementos"]["paired"]["plain_adapter - plain-image_first"]  # here the "adapted" model is plain
    assert same["n"] == 2 and same["diff"] == 0
    assert all(r["n"] == 2 and 0 <= r["mean_overlap"] <= 1 for r in report["mementos"]["rows"])
    # the rule judge fills the judge column (a random tiny model's reply states no event: 1)
    assert all(1 <= r["mean_judge_score"] <= 5 for r in report["mementos"]["rows"])
    assert "not an LLM judge" in report["mementos"]["judge"]
    assert [r["row"] for r in report["navigation"]["rows"]] == ["plain-image_first", "loop-image_first",
                                                              "plain_adapter", "expert"]
    assert all(r["n"] == 1 and r["mean_final_distance"] >= 0 for r in report["navigation"]["rows"])
    by = {r["row"]: r for r in report["mementos"]["rows"]}  # paired over the same sequences
    pair = report["mementos"]["paired"]["loop-image_first - plain-image_first"]
    assert pair["n"] == 2 and pair["diff"] == pytest.approx(by["loop-image_first"]["mean_judge_score"]
                                                            - by["plain-image_first"]["mean_judge_score"])
    assert report["navigation"]["paired"]["loop-image_first - plain-image_first"]["n"] == 1
    expert = report["navigation"]["rows"][-1]  # the simulator-state expert on the same episode and steps
    assert expert["mean_final_distance"] <= expert["mean_start_distance"] and expert["malformed_rate"] == 0
    md = out.with_suffix(".md").read_text()
    assert "| loop, image first |" in md and "| expert (simulator state, no model) |" in md


def test_bench_mini_heldout_loss_is_paired_per_row(tmp_path):
    from edgevr.backbones import load_backbone
    from edgevr.reasoner import resolve_reasoner

    spec = importlib.util.spec_from_file_location("bench_mini", ROOT / "benchmarks" / "bench_mini.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    bb = load_backbone("tiny-qwen2.5-vl")
    test = mod.write_split(tmp_path / "data", 6, False, (96, 54))
    lo = mod.heldout_loss(bb, resolve_reasoner("random:0", bb), test, 5)
    assert lo["rows"] == 5 and lo["trained_loop"] != lo["untrained_loop"]
    d = lo["trained_minus_untrained"]
    assert d["diff"] == pytest.approx(lo["trained_loop"] - lo["untrained_loop"], abs=1e-12)
    assert d["ci"][0] <= d["diff"] <= d["ci"][1] and d["ci"][0] < d["ci"][1]
    assert 0 <= lo["rows_lower_with_trained"] <= 1
    assert len((tmp_path / "data" / "test_as_trained.jsonl").read_text().splitlines()) == 5


def test_stage_v_targets_each_person_of_a_people_scene_at_their_own_tokens():
    from edgevr.synth import make_people_sample

    r = recipe()
    s = make_people_sample(7, 1, (320, 180))
    t = r.token_targets(s.info, 9, 16)
    assert bool((t["scene_pose"] == -100).all()) and bool((t["scene_side"] == -100).all())  # never "the asked one"
    for p in s.info["people"]:
        x0, y0, x1, y1 = p["box"]
        r0, c0 = int((y0 + y1) / 2 * 9), int((x0 + x1) / 2 * 16)  # the token at the box's centre
        k = r0 * 16 + c0
        assert t["who"][k] == r.WHO.index("person")
        assert r.POSES[int(t["pose"][k])] == p["behaviour"]


def test_the_random_hint_has_a_random_direction_and_at_most_the_patch_norm():
    import torch

    r = recipe()
    pt = torch.arange(40)
    norms = [r.RandomHint(3.0, 16, seed).hint(None, pt, pt).norm(dim=-1) for seed in range(20)]
    assert all(n.shape == (40,) and torch.allclose(n, n[0].expand(40)) for n in norms)  # one scale per image
    scales = torch.stack([n[0] for n in norms])
    assert float(scales.min()) >= 0.0 and float(scales.max()) <= 3.0 and float(scales.std()) > 0.3
    a, b = r.RandomHint(3.0, 16, 1).hint(None, pt, pt), r.RandomHint(3.0, 16, 1).hint(None, pt, pt)
    assert torch.equal(a, b) and not torch.equal(a, r.RandomHint(3.0, 16, 2).hint(None, pt, pt))
    pe = torch.zeros(40, 16, dtype=torch.float16)
    assert r.RandomHint(3.0, 16, 1).add_hint(None, pe, pt, pt).dtype == torch.float16


def test_the_layout_continuation_trains_in_the_pass2_layout_and_saves_a_loadable_backbone(tmp_path):
    from edgevr.backbones import load_backbone

    r = recipe()
    data = tmp_path / "data"
    r.make_data(data, r.BUDGETS["tiny"], 0)
    spec = importlib.util.spec_from_file_location("layout_continue", ROOT / "training" / "mini" / "layout_continue.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "lc"
    assert mod.main(["--model", "tiny-qwen2.5-vl", "--data", str(data), "--out", str(out), "--steps", "4",
                     "--batch", "4", "--share", "1.0", "--threads", "1"]) == 0
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows] == [1, 2, 3, 4] and all(x["pass2_rows"] == 4 for x in rows)  # --share 1.0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mcq_rows"] > 0 and summary["text_rows"] > 0 and not summary["people"]
    bb = load_backbone(str(out / "model"))  # a checkpoint directory the engines load
    assert bb.llm_width == load_backbone("tiny-qwen2.5-vl").llm_width


def test_reasoner_sweep_trains_and_selects_on_the_people_split(tmp_path):
    """training/mini/reasoner_sweep.py --people: stage 1's rows, validation and selection all come from the people
    split (the question names one of 2-3 people), the sweep picks an lr and the full run trains it."""
    spec = importlib.util.spec_from_file_location("reasoner_sweep", ROOT / "training" / "mini" / "reasoner_sweep.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "rs"
    assert mod.main(["--out", str(out), "--model", "tiny-qwen2.5-vl", "--budget", "tiny", "--people", "--order",
                     "prompt_first", "--n-lrs", "2", "--short-steps", "2", "--steps", "2", "--select", "4",
                     "--threads", "1"]) == 0
    res = json.loads((out / "result.json").read_text())
    assert len(res["sweep"]["runs"]) == 2 and res["best_lr"] in [r["lr"] for r in res["sweep"]["runs"]]
    assert res["full"]["final"]["step"] == 2 and (out / "best" / "reasoner" / "reasoner.safetensors").is_file()
    people = {json.loads(x)["image"] for x in (out / "data" / "mcq_train.jsonl").read_text().splitlines()
              if "asked" in json.loads(x)}
    rows = [json.loads(x) for x in (out / "data" / "mcqtext_train_people.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and {r["image"] for r in rows} == people  # the people rows, taught as text answers
    assert len((out / "data" / "mcqtext_val_people.jsonl").read_text().splitlines()) == 1
    select = [json.loads(x) for x in (out / "data" / "mcq_select_people.jsonl").read_text().splitlines()]
    assert len(select) == 4 and all(len(r["people"]) in (2, 3) for r in select)
    with pytest.raises(SystemExit, match="people scenes"):
        mod.main(["--out", str(tmp_path / "x"), "--model", "tiny-qwen2.5-vl", "--budget", "full", "--people"])


def _bench(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_reasoner_pairs_its_configurations_on_one_split_in_one_order(tmp_path):
    """benchmarks/bench_reasoner.py: plain, the duplicated image and a reasoner on the same items of one split
    (here the people split at the selection seed, prompt-first), paired over the items both ran; --gate says
    whether the duplicate is within 1 point of plain (exit 1 when not); the mismatched control's pass 1 asks the
    same question about another person of the scene."""
    mod = _bench("bench_reasoner")
    js = tmp_path / "r.json"
    split = ["--model", "tiny-qwen2.5-vl", "--reasoner", "random:0", "--configs",
             "plain,duplicate,trained,self_hint,mismatched,plain_adapter", "--plain-adapter", "tiny-qwen2.5-vl",
             "--people", "--order", "prompt_first", "--seed", "300", "--n", "3", "--control-n", "2",
             "--max-new-tokens", "4", "--out", str(tmp_path / "o")]
    rc = mod.main(split + ["--gate", "--json", str(js)])
    rep = json.loads(js.read_text())
    assert rep["order"] == "prompt_first" and rep["split"]["people"] and rep["split"]["synth_seed"] == 300
    assert {r["config"]: r["n"] for r in rep["rows"]} == {"plain": 3, "duplicate": 2, "trained": 3, "self_hint": 2,
                                                          "mismatched": 2, "plain_adapter": 2}
    assert rep["paired"]["trained_minus_plain"]["n"] == 3 and rep["paired"]["duplicate_minus_plain"]["n"] == 2
    assert rep["paired"]["trained_minus_self_hint"]["n"] == 2 and rep["paired"]["trained_minus_mismatched"]["n"] == 2
    same = rep["paired"]["plain_adapter_minus_plain"]  # here the "adapted" model is the plain one itself
    assert same["n"] == 2 and same["disagree"] == 0 and same["accuracy"]["diff"] == 0
    recs = [json.loads(x) for x in (tmp_path / "o" / "people-seed300" / "mismatched" / "records.jsonl").read_text()
            .splitlines()]
    for r in recs:  # the same question and options, about someone else
        first, asked = r["pass1_prompt"].splitlines(), r["prompt"].splitlines()
        assert len(first) == len(asked) == 6 and all(a != b for a, b in zip(first[:5], asked[:5]))
        assert first[5] == asked[5]
    assert rc == (0 if rep["gate"]["pass"] else 1)
    again = mod.main(split + ["--report-only", "--json", str(tmp_path / "again.json")])
    assert again == 0 and json.loads((tmp_path / "again.json").read_text())["rows"] == rep["rows"]  # from the records


def test_the_layout_gate_wants_the_duplicate_within_a_point_and_no_extra_letter_errors():
    gate = _bench("bench_reasoner").layout_gate

    def verdict(acc_diff, plain_letter, dup_letter):
        rows = [dict(config="plain", letter_error_given_phrase=plain_letter),
                dict(config="duplicate", letter_error_given_phrase=dup_letter)]
        return gate(rows, {"duplicate_minus_plain": {"n": 1000, "accuracy": {"diff": acc_diff}}})["pass"]

    assert verdict(-0.004, 0.003, 0.002) and verdict(-0.010, 0.040, 0.050)
    assert not verdict(-0.023, 0.047, 0.050)  # the shipped backbone's accuracy gap
    assert not verdict(+0.002, 0.010, 0.025)  # right phrases, wrong letters
    assert gate([dict(config="plain", letter_error_given_phrase=0.0)], {}) is None  # nothing to gate


def test_the_mismatched_question_wants_the_loop_and_people_rows(tmp_path):
    from edgevr.datasets import read_intentions
    from edgevr.eval import EvalConfig, run_eval
    from edgevr.synth import make_people_sample, make_sample

    base = dict(task="intentions", model="tiny-qwen2.5-vl", reasoner="random:0", max_new_tokens=2,
                mismatched_question=True)
    with pytest.raises(EdgevrError, match="needs --mode loop"):
        run_eval(EvalConfig(**base, mode="baseline", out=str(tmp_path / "b")), progress=False)
    s = make_sample(0, 5, (160, 90))
    s.image.save(tmp_path / "a.png")
    (tmp_path / "plain.jsonl").write_text(json.dumps(s.row("a.png")) + "\n")
    with pytest.raises(EdgevrError, match="needs people-split rows"):
        run_eval(EvalConfig(**base, data=str(tmp_path / "plain.jsonl"), out=str(tmp_path / "p")), progress=False)
    row = make_people_sample(0, 5, (160, 90)).row("a.png")
    rec = read_intentions(_write(tmp_path / "people.jsonl", row)).records[0]
    assert rec.who == row["who"] and len(rec.others) == len(row["people"]) - 1 and rec.who not in rec.others
    with pytest.raises(EdgevrError, match="'who' must name people"):
        read_intentions(_write(tmp_path / "bad.jsonl", row | {"asked": (row["asked"] + 1) % len(row["people"])}))


def _write(path, row: dict):
    path.write_text(json.dumps(row) + "\n")
    return path
