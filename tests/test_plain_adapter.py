"""The plain + adapter control of issue 27: `edgevr train --plain-adapter` trains LoRA alone on the plain model's
one-pass loss (no reasoner, no second pass) and saves it merged into OUT/model; training/mini/plain_adapter.py gives it
the reasoner's parameter count and picks its learning rate by the validation loss. On the tiny Qwen preset."""

import importlib.util
import json
import shutil
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from edgevr import synth
from edgevr.backbones import load_backbone
from edgevr.cli import main as cli_main
from edgevr.datasets import read_train
from edgevr.errors import EdgevrError
from edgevr.reasoner import VisualReasoner
from edgevr.sequence import build_plan
from edgevr.train import Examples, TrainConfig, eval_loss, mcq_accuracy, train, train_model
from edgevr.train.distributed import Dist
from edgevr.train.model import build_model
from edgevr.train.trainer import accumulate

ROOT = Path(__file__).resolve().parents[1]
MODEL = "tiny-qwen2.5-vl"
ANSWERS = ["wait", "go", "calm hand up", "urgent", "phone while waiting", "no"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    (d / "images").mkdir()
    rows = []
    for i, s in enumerate(synth.generate(len(ANSWERS), 0, size=(112, 84))):
        s.image.save(d / "images" / f"{i}.png")
        rows.append({"image": f"images/{i}.png", "question": "who waits?", "answer": ANSWERS[i]})
    (d / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (d / "val.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:2]))
    return d


def cfg(folder, out, **kw) -> TrainConfig:
    base = dict(model=MODEL, data=str(folder / "train.jsonl"), val_data=str(folder / "val.jsonl"), out=str(out),
                image_height=84, batch_size=2, steps=3, lr=1e-2, warmup=0, lora_dropout=0.0, plain_adapter=True,
                progress=False)
    return TrainConfig(**(base | kw))


def baseline_ids(bb, ex: Examples, i: int) -> tuple[list[int], list[int]]:
    """(the plain model's prompt ids as `edgevr run --mode baseline` builds them, row i's answer ids)."""
    return build_plan(bb, ex.records[i].prompt, ex.get(i)[0], baseline=True).pass1_ids, ex.answers[i]


@torch.no_grad()
def hf_loss(bb, ex: Examples, rows: list[int]) -> float:
    """The reference: transformers' own forward with labels on the baseline layout (one image, prompt, answer), row
    by row; the summed answer-token cross-entropy. bb.model's LoRA, if any, is on."""
    total = 0.0
    for i in rows:
        prompt, answer = baseline_ids(bb, ex, i)
        ids, labels = torch.tensor([prompt + answer]), torch.tensor([[-100] * len(prompt) + answer])
        total += float(bb.model(**bb.hf_inputs(ids, [ex.get(i)[0]]), labels=labels).loss) * len(answer)
    return total


def test_the_loss_is_the_plain_models_one_pass_with_its_lora_on(data):
    c = cfg(data, "unused")
    t = build_model(c, Dist())
    assert t.reasoner is None and t.plain
    ex = Examples(t.bb, read_train(c.data).records, c)
    rows = [0, 1, 2]
    tokens = sum(ex.n_tokens(i) for i in rows)

    def loss() -> float:  # the trainer's objective (summed token loss of the micro-batch)
        s, _, _ = accumulate(t, ex, [rows], tokens, nullcontext())
        for p in t.params():
            p.grad = None
        return float(s)

    plain = hf_loss(load_backbone(MODEL), ex, rows)  # the plain model, no adapter at all
    assert loss() == pytest.approx(plain, rel=1e-5)  # step 0: LoRA B = 0
    with torch.no_grad():
        for name, p in t.bb.model.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.05, generator=torch.Generator().manual_seed(len(name)))
    with_lora = hf_loss(t.bb, ex, rows)
    assert abs(with_lora - plain) > 1e-2 * tokens  # the adapter now changes the plain model's answer...
    assert loss() == pytest.approx(with_lora, rel=1e-5)  # ...and the control's loss is its one pass with LoRA on
    val = Examples(t.bb, ex.records[:3], c)  # the validation loss is the same loss, as a token mean
    assert eval_loss(t.bb, None, val, batch_size=2, plain=True, final_lora=True) == pytest.approx(with_lora / tokens,
                                                                                                 rel=1e-5)


def test_only_lora_trains_and_the_merged_checkpoint_gives_the_lora_models_logits(data, tmp_path):
    fresh = load_backbone(MODEL)
    before = {k: v.clone() for k, v in fresh.model.state_dict().items()}
    summary, t = train_model(cfg(data, tmp_path))
    assert t.reasoner is None and not (tmp_path / "reasoner").exists()
    after = {k.replace("base_layer.", ""): v for k, v in t.bb.model.state_dict().items() if "lora_" not in k}
    assert after.keys() == before.keys() and all(torch.equal(after[k], before[k]) for k in before)
    assert {n for n, p in t.bb.model.named_parameters() if p.requires_grad} == \
        {n for n, _ in t.bb.model.named_parameters() if "lora_" in n}
    lora_b = [p for n, p in t.bb.model.named_parameters() if "lora_B" in n]
    assert lora_b and all(p.abs().sum() > 0 for p in lora_b)  # LoRA B starts at zero and has moved
    assert summary["trainable_params"] == sum(p.numel() for p in t.bb.lora_parameters()) == 8 * 2048  # rank 8
    ckpt = load_file(str(tmp_path / "checkpoints" / "step-3" / "trainable.safetensors"))
    assert ckpt and all(k.startswith("lora.") for k in ckpt)

    model_dir = tmp_path / "model"
    assert {f.suffix for f in model_dir.iterdir()} <= {".json", ".jinja", ".safetensors"}
    merged = load_backbone(str(model_dir))
    assert merged.model.state_dict().keys() == before.keys()  # a plain checkpoint: no adapter tensors
    ex = Examples(merged, read_train(str(data / "val.jsonl")).records, cfg(data, tmp_path))
    prompt, answer = baseline_ids(merged, ex, 0)
    ids, x = torch.tensor([prompt + answer]), ex.get(0)[0]
    t.bb.model.eval()
    with torch.no_grad():
        want = t.bb.model(**t.bb.hf_inputs(ids, [x])).logits
        got = merged.model(**merged.hf_inputs(ids, [x])).logits
        untrained = fresh.model(**fresh.hf_inputs(ids, [x])).logits
    assert torch.allclose(got, want, atol=1e-4, rtol=0)
    assert not torch.allclose(untrained, want, atol=1e-2)
    assert eval_loss(merged, None, ex, plain=True) == pytest.approx(summary["val_loss"], abs=1e-5)


def test_a_resumed_control_matches_an_uninterrupted_one(data, tmp_path):
    c = cfg(data, tmp_path, steps=4, save_every=2, keep=0, lora_dropout=0.05)  # dropout: the RNG comes back too
    train(c)
    want = load_file(str(tmp_path / "model" / "model.safetensors"))
    shutil.rmtree(tmp_path / "checkpoints" / "step-4")
    shutil.rmtree(tmp_path / "model")
    (tmp_path / "summary.json").unlink()
    assert train(replace(c, resume=True))["steps"] == 4
    got = load_file(str(tmp_path / "model" / "model.safetensors"))
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert [json.loads(x)["step"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3, 4]


def test_the_mcq_accuracy_is_the_merged_checkpoints_plain_answers(tmp_path):
    summary = train(TrainConfig(model=MODEL, data="synthetic", out=str(tmp_path), synth_n=10, synth_size="112x84",
                                image_height=84, steps=2, batch_size=2, mcq_eval=3, plain_adapter=True,
                                progress=False))
    merged = load_backbone(str(tmp_path / "model"))  # the engines run the plain model with LoRA off: the merged one
    want = mcq_accuracy(merged, None, str(tmp_path / "data" / "val.jsonl"), 3, 84, mode="baseline")
    assert summary["val_mcq_acc"] == want and summary["val_loss"] > 0


@pytest.mark.parametrize("kw, flag", [(dict(stage=2), "--stage 2"), (dict(no_mlp=True), "--no-mlp"),
                                      (dict(self_hint=True), "--self-hint"), (dict(hint_max=1.0), "--hint-max 1.0")])
def test_the_loops_settings_are_refused_in_one_line(data, tmp_path, kw, flag):
    with pytest.raises(EdgevrError, match="--plain-adapter") as e:
        train(cfg(data, tmp_path / "out", **kw))
    assert flag in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "out").exists()  # refused before anything is loaded or written


def test_the_cli_refuses_the_loops_settings_and_the_sweep(data, tmp_path, capsys):
    args = ["--plain-adapter", "--model", MODEL, "--data", str(data / "train.jsonl"), "--out", str(tmp_path / "o")]
    assert cli_main(["train", *args, "--stage", "2", "--no-mlp"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("edgevr: error: --plain-adapter") and "--stage 2, --no-mlp" in err and "\n" not in err
    assert cli_main(["sweep", *args]) == 2
    assert "sweep: --plain-adapter" in capsys.readouterr().err


def test_the_recipe_matches_the_reasoners_parameter_count_and_picks_the_lr_by_validation_loss(tmp_path):
    spec = importlib.util.spec_from_file_location("plain_adapter", ROOT / "training" / "mini" / "plain_adapter.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "pa"
    assert mod.main(["--out", str(out), "--model", MODEL, "--budget", "tiny", "--lrs", "1e-3,3e-3", "--short-steps",
                     "2", "--steps", "2", "--threads", "1"]) == 0
    res = json.loads((out / "result.json").read_text())
    bb = load_backbone(MODEL)
    n = sum(p.numel() for p in VisualReasoner.for_backbone(bb).parameters())  # no shipped reasoner: a fresh one's
    bb.add_lora(rank=1)
    per_rank = sum(p.numel() for p in bb.lora_parameters())
    assert res["reasoner_params"] == n and res["lora_params_per_rank"] == per_rank
    rank = res["lora_rank"]
    assert res["lora_params"] == rank * per_rank
    assert all(abs(rank * per_rank - n) <= abs(r * per_rank - n) for r in (rank - 1, rank + 1))  # the closest rank
    assert [r["lr"] for r in res["sweep"]] == [1e-3, 3e-3]
    assert res["best_lr"] == min(res["sweep"], key=lambda r: r["val_loss"])["lr"]
    assert res["full"]["steps"] == 2 and res["val_loss"] == res["full"]["val_loss"] < res["val_loss_plain"]
    assert res["val_loss_merged"] == pytest.approx(res["val_loss"], abs=1e-5)
    state = json.loads((out / "best" / "checkpoints" / "step-2" / "state.json").read_text())["config"]
    assert state["plain_adapter"] and state["lora_rank"] == rank and state["lr"] == res["best_lr"]
    assert state["data"] == res["stage1_rows"] and state["val_data"] == res["val_rows"]  # the reasoner's rows
    assert len(Path(res["stage1_rows"]).read_text().splitlines()) == 8  # the tiny budget's stage1_rows
    assert load_backbone(res["model"]).llm_width == bb.llm_width
    assert {"sweep_s", "full_s", "total_s"} <= res["walls"].keys() and res["machine"]
