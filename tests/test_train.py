"""The trainer (edgevr train / sweep / merge) on the tiny Qwen preset and 112x84 frames."""

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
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
from edgevr.reasoner import resolve_reasoner
from edgevr.train import Examples, TrainConfig, train, train_model
from edgevr.train.data import global_batch, shard
from edgevr.train.distributed import Dist
from edgevr.train.model import build_model
from edgevr.train.trainer import accumulate

ROOT = Path(__file__).resolve().parents[1]
MODEL = "tiny-qwen2.5-vl"
ANSWERS = ["wait", "go", "calm hand up", "urgent", "phone while waiting", "no", "interrupting now", "ok"]


def env():
    return dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1",
                TOKENIZERS_PARALLELISM="false")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """8 synthetic frames with short generic rows whose answers differ in length; 2-row and bad-row files."""
    d = tmp_path_factory.mktemp("data")
    (d / "images").mkdir()
    rows = []
    for i, s in enumerate(synth.generate(8, 0, size=(112, 84))):
        s.image.save(d / "images" / f"{i}.png")
        rows.append({"image": f"images/{i}.png", "question": "who waits?", "answer": ANSWERS[i]})
    (d / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (d / "two.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:2]))
    bad = rows[:3] + [dict(rows[3], image="images/missing.png"), dict(rows[4], answer=""), rows[5]]
    (d / "bad.jsonl").write_text("".join(json.dumps(r) + "\n" for r in bad))
    return d


def cfg(folder, out, **kw) -> TrainConfig:
    base = dict(model=MODEL, data=str(folder / "train.jsonl"), out=str(out), image_height=84, batch_size=2,
                steps=3, lr=3e-3, warmup=0, reasoner_dropout=0.0, lora_dropout=0.0, progress=False)
    return TrainConfig(**(base | kw))


def reasoner_weights(out) -> dict:
    return load_file(str(Path(out) / "reasoner" / "reasoner.safetensors"))


def lora_weights(out) -> dict:
    return load_file(str(Path(out) / "reasoner" / "lora" / "adapter_model.safetensors"))


def assert_same(a: dict, b: dict, atol=1e-6):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], atol=atol, rtol=1e-5), (k, (a[k] - b[k]).abs().max())


def metric(out, key: str) -> list[float]:
    return [json.loads(line)[key] for line in (Path(out) / "metrics.jsonl").read_text().splitlines()]


def losses(out) -> list[float]:
    return metric(out, "loss")


def test_only_reasoner_and_lora_change(data, tmp_path):
    fresh = {k: v.clone() for k, v in load_backbone(MODEL).model.state_dict().items()}
    summary, t = train_model(cfg(data, tmp_path, stage=2, steps=4, lr=1e-2))
    after = t.bb.model.state_dict()
    base = {k.replace("base_layer.", ""): v for k, v in after.items() if "lora_" not in k}
    assert base.keys() == fresh.keys()
    assert all(torch.equal(base[k], fresh[k]) for k in fresh), "a backbone tensor changed"
    lora_b = [p for n, p in t.bb.model.named_parameters() if "lora_B" in n]
    assert lora_b and all(p.abs().sum() > 0 for p in lora_b)  # LoRA B starts at zero and has moved
    assert t.reasoner.unmerge.weight.abs().sum() > 0  # so does the reasoner's zero-initialised unmerger
    trainable = {n for n, p in t.bb.model.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    assert (tmp_path / "reasoner" / "lora" / "adapter_config.json").is_file()
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert {"loss", "lr", "hint_ratio", "grad_norm"} <= rows[0].keys()
    assert rows[0]["hint_ratio"] == 0.0 < rows[-1]["hint_ratio"]  # the untrained loop adds no hint


def test_loss_decreases_on_a_fixed_batch(data, tmp_path):
    train(cfg(data, tmp_path, data=str(data / "two.jsonl"), steps=30, seed=1))
    seq = losses(tmp_path)
    assert len(seq) == 30
    assert seq[-1] < seq[0] - 0.05
    assert sum(seq[-5:]) < sum(seq[:5])


def test_grad_accumulation_equals_one_big_batch(data, tmp_path):
    # the micro-batches hold different numbers of answer tokens, so a per-micro-batch mean would differ
    assert len({len(a) for a in ANSWERS}) > 2
    c = cfg(data, tmp_path / "grads", stage=2, reasoner_dropout=0.0, lora_dropout=0.0)
    t = build_model(c, Dist())
    with torch.no_grad():  # a non-zero hint and LoRA B, so every reasoner / LoRA tensor gets a gradient
        t.reasoner.randomize(0)
        for n, p in t.bb.model.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.02)
    ex = Examples(t.bb, read_train(c.data).records, c)
    batch = list(range(8))
    total = sum(ex.n_tokens(i) for i in batch)
    grads, no_amp = {}, torch.autocast("cpu", enabled=False)
    for b in (8, 4, 2, 1):  # one batch of 8 = 2 x 4 = 4 x 2 = 8 x 1
        loss, _, _ = accumulate(t, ex, [batch[i:i + b] for i in range(0, 8, b)], total, no_amp)
        grads[b] = (float(loss), [p.grad.clone() for p in t.params()])
        t.reasoner.zero_grad(set_to_none=True)
        t.bb.model.zero_grad(set_to_none=True)
    assert all(g.abs().sum() > 0 for g in grads[8][1])
    for b in (4, 2, 1):
        assert grads[b][0] == pytest.approx(grads[8][0], rel=1e-6)
        for g, ref in zip(grads[b][1], grads[8][1]):
            assert float((g - ref).norm() / ref.norm()) < 1e-4  # measured: ~5e-7
    # the naive version (mean per micro-batch, averaged over micro-batches) is visibly wrong on this data
    for mb in [batch[:2], batch[2:4], batch[4:6], batch[6:]]:
        accumulate(t, ex, [mb], 4 * sum(ex.n_tokens(i) for i in mb), no_amp)
    naive = [p.grad for p in t.params()]
    assert max(float((g - ref).norm() / ref.norm()) for g, ref in zip(naive, grads[8][1])) > 1e-2

    # end to end: 2 optimizer steps with batch 4 x accum 1 == 2 x 2 == 1 x 4
    ref = cfg(data, tmp_path / "4x1", batch_size=4, grad_accum=1, steps=2)
    train(ref)
    for b, k in [(2, 2), (1, 4)]:
        out = tmp_path / f"{b}x{k}"
        train(replace(ref, out=str(out), batch_size=b, grad_accum=k))
        assert_same(reasoner_weights(ref.out), reasoner_weights(out), atol=1e-4)
        assert metric(out, "loss") == pytest.approx(metric(ref.out, "loss"), rel=1e-6)
        assert metric(out, "grad_norm") == pytest.approx(metric(ref.out, "grad_norm"), rel=1e-4)


def test_row_losses_are_per_row_whatever_the_batching(data, tmp_path):
    # the held-out comparison of two reasoners is paired per row: padding a row into a batch must not change it
    from edgevr.loop import two_pass_loss
    from edgevr.train import eval_loss, row_losses

    c = cfg(data, tmp_path / "rows", stage=1)
    t = build_model(c, Dist())
    with torch.no_grad():
        t.reasoner.randomize(0)
    ex = Examples(t.bb, read_train(c.data).records, c)
    sums, counts = row_losses(t.bb, t.reasoner, ex, batch_size=8)
    one = row_losses(t.bb, t.reasoner, ex, batch_size=1)
    assert counts == one[1] == [ex.n_tokens(i) for i in range(8)] and len(set(counts)) > 2
    assert sums == pytest.approx(one[0], rel=1e-5)
    assert all(x > 0 for x in sums) and len(set(round(x, 4) for x in sums)) == 8
    with torch.no_grad():  # the token-weighted mean over the whole batch at once
        t.reasoner.eval()
        mean, _ = two_pass_loss(t.bb, t.reasoner, *ex.batch(list(range(8))))
    assert sum(sums) / sum(counts) == pytest.approx(float(mean), rel=1e-5)
    assert eval_loss(t.bb, t.reasoner, ex, batch_size=3) == pytest.approx(float(mean), rel=1e-5)


def test_global_batch_is_deterministic_and_shards_cover_it():
    b = global_batch(3, 10, 4, seed=0)
    assert b == global_batch(3, 10, 4, seed=0) and len(set(b)) == 4
    epoch = [i for s in range(5) for i in global_batch(s, 10, 2, seed=0)]
    assert sorted(epoch) == list(range(10))  # one epoch sees every sample once
    parts = [shard(b, Dist(rank=r, world=2), micro=1, accum=2) for r in range(2)]
    assert sorted(i for p in parts for mb in p for i in mb) == sorted(b)


def test_kill_and_resume_matches_an_uninterrupted_run(data, tmp_path):
    args = ["--model", MODEL, "--data", str(data / "train.jsonl"), "--image-height", "84", "--batch-size", "2",
            "--steps", "24", "--save-every", "4", "--keep", "2", "--stage", "2", "--lr", "3e-3", "--seed", "3",
            "--no-progress"]  # dropout on (reasoner 0.1, LoRA 0.05): the RNG state has to come back too
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "edgevr", "train", *args, "--out", str(out)]
    proc = subprocess.Popen(cmd, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        rows = metrics.read_text().splitlines() if metrics.is_file() else []
        if len(rows) >= 6:
            break
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert not (out / "reasoner").exists()
    done = sorted(int(p.name.split("-")[1]) for p in (out / "checkpoints").glob("step-*"))
    assert done and done[-1] < 24 and len(done) <= 2
    subprocess.run(cmd + ["--resume"], env=env(), check=True, stdout=subprocess.DEVNULL)

    ref = tmp_path / "straight"
    cli_main(["train", *args, "--out", str(ref)])
    assert_same(reasoner_weights(ref), reasoner_weights(out))
    assert_same(lora_weights(ref), lora_weights(out))
    assert losses(out) == pytest.approx(losses(ref), abs=1e-6)  # metrics.jsonl has each step once


def test_two_gloo_processes_match_one_process(data, tmp_path):
    args = ["train", "--model", MODEL, "--data", str(data / "train.jsonl"), "--image-height", "84", "--steps", "3",
            "--stage", "2", "--lr", "3e-3", "--reasoner-dropout", "0", "--lora-dropout", "0", "--warmup", "0",
            "--grad-accum", "2", "--no-progress"]
    ddp = tmp_path / "ddp"
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                    "-m", "edgevr", *args, "--batch-size", "1", "--out", str(ddp)], env=env(), check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=180)
    summary = json.loads((ddp / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["global_batch"] == 4
    assert summary["rank_max_abs_diff"] == 0.0  # both ranks hold identical reasoner + LoRA weights
    one = tmp_path / "one"
    cli_main([*args, "--batch-size", "2", "--out", str(one)])  # same global batch of 4 in one process
    assert_same(reasoner_weights(one), reasoner_weights(ddp), atol=1e-4)
    assert_same(lora_weights(one), lora_weights(ddp), atol=1e-4)
    assert metric(ddp, "loss") == pytest.approx(metric(one, "loss"), rel=1e-6)  # all-reduced, not per-rank
    assert metric(ddp, "grad_norm") == pytest.approx(metric(one, "grad_norm"), rel=1e-4)  # summed, not averaged


def test_sweep_and_merge_give_a_loadable_reasoner(data, tmp_path):
    out = tmp_path / "sweep"
    rc = cli_main(["sweep", "--model", MODEL, "--data", str(data / "train.jsonl"), "--val-data",
                   str(data / "two.jsonl"), "--image-height", "84", "--batch-size", "2", "--steps", "2", "--stage",
                   "2", "--n-lrs", "3", "--lr-min", "1e-4", "--lr-max", "1e-2", "--no-progress", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "sweep.json").read_text())
    assert [r["lr"] for r in res["runs"]] == pytest.approx([1e-4, 1e-3, 1e-2])
    ranked = sorted(res["runs"], key=lambda r: r["val_loss"])
    assert res["best"] == [ranked[0]["lr"], ranked[1]["lr"]]
    table = (out / "sweep.md").read_text()
    assert len([x for x in table.splitlines() if x.startswith("| ")]) == 5 and "merged" in table  # header, 3, merged
    assert (out / "loss_curves.png").read_bytes()[:4] == b"\x89PNG"
    a, b = (load_file(str(Path(r["dir"]) / "reasoner" / "reasoner.safetensors")) for r in ranked[:2])
    m = load_file(str(out / "merged" / "reasoner.safetensors"))
    assert_same(m, {k: 0.5 * a[k] + 0.5 * b[k] for k in a})
    assert (out / "merged" / "lora" / "adapter_model.safetensors").is_file()

    c = tmp_path / "c"
    assert cli_main(["merge", str(Path(ranked[0]["dir"]) / "reasoner"), str(Path(ranked[1]["dir"]) / "reasoner"),
                     "--alpha", "0.25", "--out", str(c)]) == 0
    assert_same(load_file(str(c / "reasoner.safetensors")), {k: 0.25 * a[k] + 0.75 * b[k] for k in a})

    bb = load_backbone(MODEL)  # the engine's loader picks up the adapter next to the reasoner
    assert resolve_reasoner(str(out / "merged"), bb) is not None and bb.peft_model is not None
    run = subprocess.run([sys.executable, "-m", "edgevr", "run", "--model", MODEL, "--reasoner", str(out / "merged"),
                          "--image", str(data / "images" / "0.png"), "--prompt", "who waits?",
                          "--max-new-tokens", "4"], env=env(), capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_a_continued_sweep_retrains_only_what_did_not_finish(data, tmp_path):
    from edgevr.train.config import SweepConfig
    from edgevr.train.sweep import sweep

    base = cfg(data, tmp_path / "s", val_data=str(data / "two.jsonl"))
    s = SweepConfig(n_lrs=2, lr_min=1e-4, lr_max=1e-3, top=1)
    first = sweep(base, s)
    done = Path(first["runs"][0]["dir"])
    stamp = (done / "metrics.jsonl").stat().st_mtime_ns
    (Path(first["runs"][1]["dir"]) / "summary.json").unlink()  # the second run was interrupted
    again = sweep(base, s)
    assert (done / "metrics.jsonl").stat().st_mtime_ns == stamp  # the finished run was reused, not retrained
    assert [r["val_loss"] for r in again["runs"]] == pytest.approx([r["val_loss"] for r in first["runs"]])
    other = sweep(dataclasses.replace(base, steps=4), s)  # another configuration is never taken for a finished one
    assert (done / "metrics.jsonl").stat().st_mtime_ns != stamp and len(losses(done)) == 4 and other


def test_bad_rows_name_file_and_line_or_are_skipped(data, tmp_path):
    bad = data / "bad.jsonl"
    with pytest.raises(EdgevrError, match=re.escape(f"{bad}:4: image not found")):
        train(cfg(data, tmp_path / "a", data=str(bad)))
    p = subprocess.run([sys.executable, "-m", "edgevr", "train", "--data", str(bad), "--out", str(tmp_path / "b"),
                        "--steps", "1", "--image-height", "84"], env=env(), capture_output=True, text=True)
    assert p.returncode == 2 and f"{bad}:4:" in p.stderr and "Traceback" not in p.stderr
    summary = train(cfg(data, tmp_path / "c", data=str(bad), skip_bad=True, steps=1))
    assert summary["skipped_rows"] == 2  # the missing image (line 4) and the empty answer (line 5)


def test_synthetic_data_and_validation(tmp_path):
    summary = train(TrainConfig(model=MODEL, data="synthetic", out=str(tmp_path), synth_n=10, synth_size="112x84",
                                image_height=84, steps=2, batch_size=2, mcq_eval=2, progress=False))
    assert (tmp_path / "data" / "train.jsonl").is_file() and (tmp_path / "data" / "val.jsonl").is_file()
    assert summary["val_loss"] > 0 and 0.0 <= summary["val_mcq_acc"] <= 1.0
    meta = json.loads((tmp_path / "reasoner" / "reasoner.json").read_text())
    assert meta["backbone"] == "qwen2_5_vl"


RECIPES = sorted((ROOT / "training" / "configs").glob("*.json"))


@pytest.mark.parametrize("config", [p for p in RECIPES if p.name != "sweep.json"], ids=lambda p: p.name)
def test_train_recipe_runs_on_the_tiny_preset(config, data, tmp_path):
    raw = json.loads(config.read_text())
    assert raw["model"] and raw["stage"] in (1, 2)
    assert cli_main(["train", "--config", str(config), "--model", MODEL, "--data", str(data / "train.jsonl"),
                     "--val-data", str(data / "two.jsonl"), "--image-root", str(data), "--out", str(tmp_path),
                     "--steps", "2", "--batch-size", "1", "--grad-accum", "2", "--image-height", "84",
                     "--no-progress"]) == 0
    info = json.loads((tmp_path / "reasoner" / "train.json").read_text())
    assert info["config"]["stage"] == raw["stage"] and info["config"]["lr"] == raw["lr"]
    assert (tmp_path / "reasoner" / "lora").is_dir() == (raw["stage"] == 2)


def test_sweep_script_runs_on_the_tiny_preset(data, tmp_path):
    assert (ROOT / "training" / "configs" / "sweep.json").is_file()
    p = subprocess.run(["bash", str(ROOT / "training" / "sweep_qwen7b.sh"), "--n-lrs", "2", "--steps", "1",
                        "--batch-size", "1", "--grad-accum", "1", "--image-height", "84", "--no-progress"],
                       env=env() | dict(MODEL=MODEL, DATA=str(data / "train.jsonl"), VAL=str(data / "two.jsonl"),
                                        IMAGES=str(data), OUT=str(tmp_path / "sweep"), NPROC="1",
                                        PYTHON=sys.executable),
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert len(res["runs"]) == 2 and res["runs"][0]["lr"] == pytest.approx(1e-5)
    assert (tmp_path / "sweep" / "merged" / "lora").is_dir()  # sweep.json trains stage 2


def test_rows_with_several_images_train_over_k_spans(data, tmp_path):
    rows = [{"images": [f"images/{i}.png", f"images/{i + 1}.png"], "question": "who moved?", "answer": ANSWERS[i]}
            for i in range(0, 6, 2)]
    (data / "multi.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    loaded = read_train(data / "multi.jsonl")
    assert [len(r.image_paths) for r in loaded] == [2, 2, 2]
    train(cfg(data, tmp_path, data=str(data / "multi.jsonl"), steps=12, seed=1))
    seq = losses(tmp_path)
    assert len(seq) == 12 and all(math.isfinite(x) for x in seq) and seq[-1] < seq[0]
    bad = data / "both.jsonl"
    bad.write_text(json.dumps(dict(rows[0], image="images/0.png")) + "\n")
    with pytest.raises(EdgevrError, match="'image' or 'images'"):
        read_train(bad)



def test_a_bounded_hint_stays_near_its_bound_where_a_free_one_grows(data, tmp_path):
    """--hint-max penalises the hint/patch norm ratio above the bound: at a learning rate that blows the free
    hint up, the bounded run's ratio stays far lower (and both losses stay finite)."""
    ratios = {}
    for name, bound in (("free", 0.0), ("bounded", BOUND)):
        train(cfg(data, tmp_path / name, steps=12, lr=1e-2, hint_max=bound, hint_weight=100.0))
        rows = [json.loads(x) for x in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        assert len(rows) == 12 and all(math.isfinite(r["loss"]) for r in rows)
        ratios[name] = max(r["hint_ratio"] for r in rows[-4:])
    assert ratios["free"] > 4 * BOUND and ratios["bounded"] < 2 * BOUND, ratios


BOUND = 0.5
