"""Run state (issue 10): sealed training checkpoints and the fallback to the newest intact one, resumes that refuse
another model or settings, finished runs left alone, the lock on --out, data checked before step 1, non-finite
steps, and evaluation records keyed by their item's content."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import random_image
from PIL import Image
from safetensors.torch import load_file
from test_eval import Scripted, records, write_jsonl
from test_refuse import cli, one_line_error, tree_state

from edgevr.errors import EdgevrError
from edgevr.eval import EvalConfig, run_eval
from edgevr.train.checkpoint import SUMS, checkpoint_problem, pick_checkpoint

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """6 rows of 64x48 frames, generic format."""
    d = tmp_path_factory.mktemp("data")
    rows = []
    for i in range(6):
        random_image(i, (64, 48)).save(d / f"{i}.png")
        rows.append({"image": f"{i}.png", "question": "who waits?", "answer": ["wait", "go", "stop"][i % 3]})
    write_jsonl(d / "train.jsonl", rows)
    return d


def train_args(data, out, *extra):
    return ["train", "--data", str(data / "train.jsonl"), "--image-height", "48", "--batch-size", "2", "--steps", "2",
            "--save-every", "1", "--keep", "0", "--lr", "3e-3", "--no-progress", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def finished(data, tmp_path_factory):
    """A finished 2-step run with checkpoints step-1 and step-2."""
    out = tmp_path_factory.mktemp("run") / "r"
    from edgevr.cli import main

    assert main(train_args(data, out)) == 0
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step-1", "step-2"]
    return out


@pytest.fixture
def run(finished, tmp_path):
    """A copy of the finished run whose summary is gone (as if it had been killed after its last checkpoint)."""
    out = tmp_path / "r"
    shutil.copytree(finished, out)
    (out / "summary.json").unlink()
    shutil.rmtree(out / "reasoner")
    return out


def _flip(path: Path, at: int = 40):
    b = bytearray(path.read_bytes())
    b[at] ^= 1
    path.write_bytes(bytes(b))


CORRUPT_ROWS = [
    ("truncated", lambda d: (d / "trainable.safetensors").write_bytes((d / "trainable.safetensors").read_bytes()[:64]),
     "trainable.safetensors does not match its sha256"),
    ("zero bytes", lambda d: (d / "optimizer.safetensors").write_bytes(b""), "optimizer.safetensors does not match"),
    ("bad JSON", lambda d: (d / "state.json").write_text("{"), "state.json does not match"),
    ("missing file", lambda d: (d / "rng-rank0.safetensors").unlink(), "rng-rank0.safetensors is missing"),
    ("flipped bit", lambda d: _flip(d / "trainable.safetensors", 200), "trainable.safetensors does not match"),
    ("valid but edited state", lambda d: (d / "state.json").write_text(re.sub(
        r'"step": (\d+)', lambda m: f'"step": {int(m[1]) + 1}', (d / "state.json").read_text(), count=1)),
     "state.json does not match"),
    ("no sums", lambda d: (d / SUMS).unlink(), f"no readable {SUMS}"),
    ("sums garbage", lambda d: (d / SUMS).write_text("zz  state.json\n"), f"{SUMS} is malformed"),
    ("sums lose a file", lambda d: (d / SUMS).write_text("\n".join(
        x for x in (d / SUMS).read_text().splitlines() if "trainable" not in x) + "\n"),
     f"{SUMS} does not list trainable.safetensors"),
]


@pytest.mark.parametrize("breakage, problem", [r[1:] for r in CORRUPT_ROWS], ids=[r[0] for r in CORRUPT_ROWS])
def test_a_corrupt_checkpoint_is_detected_and_the_older_one_taken(run, breakage, problem):
    newest = run / "checkpoints" / "step-2"
    assert checkpoint_problem(newest) is None
    breakage(newest)
    assert problem in checkpoint_problem(newest)
    notes = []
    path, state = pick_checkpoint(str(run), notes.append)
    assert path.name == "step-1" and state["step"] == 1
    assert len(notes) == 1 and "checkpoint step-2 is corrupt" in notes[0] and problem in notes[0]
    breakage(run / "checkpoints" / "step-1")
    with pytest.raises(EdgevrError, match="no intact checkpoint") as e:
        pick_checkpoint(str(run), notes.append)
    assert "step-2: " in str(e.value) and "step-1: " in str(e.value) and "\n" not in str(e.value)


def test_resume_falls_back_to_the_newest_intact_checkpoint_and_ends_where_the_run_did(capsys, data, finished, run):
    (run / "checkpoints" / "step-2" / "trainable.safetensors").write_bytes(b"")
    code, out, err = cli(capsys, *train_args(data, run, "--resume"))
    assert code == 0, err
    assert err.strip().splitlines() == [f"edgevr train: checkpoint step-2 is corrupt (trainable.safetensors does not "
                                        f"match its sha256 (truncated or modified)); resuming from step-1"]
    ref, got = (load_file(str(d / "reasoner" / "reasoner.safetensors")) for d in (finished, run))
    assert all((ref[k] - got[k]).abs().max() < 1e-6 for k in ref)  # step 2 re-run exactly
    assert checkpoint_problem(run / "checkpoints" / "step-2") is None  # rewritten


def test_no_intact_checkpoint_is_one_line(capsys, data, run):
    for d in ("step-1", "step-2"):
        (run / "checkpoints" / d / "state.json").write_text("[]")
    before = tree_state(run)
    one_line_error(*cli(capsys, *train_args(data, run, "--resume"))[::2], "no intact checkpoint in")
    assert tree_state(run) == before


def test_resume_refuses_another_model_or_settings(capsys, data, run):
    before = tree_state(run)
    one_line_error(*cli(capsys, *train_args(data, run, "--resume", "--model", "tiny-gemma3"))[::2],
                   "was written by another run (model: tiny-qwen2.5-vl -> tiny-gemma3)")
    code, _, err = cli(capsys, *train_args(data, run, "--resume", "--lr", "1e-3", "--stage", "2", "--batch-size", "1"))
    one_line_error(code, err, "global batch (batch size x grad accum x processes): 2 -> 1")
    assert "lr: 0.003 -> 0.001" in err and "stage: 1 -> 2" in err
    assert tree_state(run) == before
    # the same global batch split differently, and the settings that may change, resume
    code, _, err = cli(capsys, *train_args(data, run, "--resume", "--batch-size", "1", "--grad-accum", "2",
                                           "--keep", "1", "--log-every", "2"))
    assert code == 0, err


def test_resume_refuses_a_changed_checkpoint_directory(capsys, data, tmp_path):
    from edgevr.backbones.load import load_preset

    model, tok, ip, _ = load_preset("tiny-qwen2.5-vl")
    ck = tmp_path / "ck"
    model.save_pretrained(ck)
    tok.save_pretrained(ck)
    ip.save_pretrained(ck)
    out = tmp_path / "r"
    assert cli(capsys, *train_args(data, out, "--model", str(ck), "--steps", "1"))[0] == 0
    (out / "summary.json").unlink()
    c = json.loads((ck / "config.json").read_text())
    (ck / "config.json").write_text(json.dumps(c, indent=4))  # same model, other bytes: still another file
    one_line_error(*cli(capsys, *train_args(data, out, "--model", str(ck), "--steps", "1", "--resume"))[::2],
                   f"model: {ck.resolve()} (config.json sha256")


def test_resume_on_a_finished_run_changes_nothing(capsys, data, finished):
    before = tree_state(finished)
    code, out, err = cli(capsys, *train_args(data, finished, "--resume"))
    assert code == 0
    assert err.strip().splitlines() == [f"edgevr train: --resume: {finished} is already finished (2 steps, "
                                        f"summary.json); nothing to do"]
    assert json.loads(out)["steps"] == 2
    assert {k: v for k, v in tree_state(finished).items() if k != ".lock"} == \
        {k: v for k, v in before.items() if k != ".lock"}


HOLD = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.pwrite(fd, f"{os.getpid()}\\n".encode(), 0)
print("held", flush=True)
time.sleep(60)
"""


def test_a_second_process_on_the_same_out_is_refused(capsys, data, tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out / ".lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = tree_state(out)
        one_line_error(*cli(capsys, *train_args(data, out))[::2], f"{out} is in use by pid {holder.pid}")
        one_line_error(*cli(capsys, "eval", "--task", "intentions", "--synthetic-n", "10", "--size", "32x24",
                            "--out", str(out))[::2], f"{out} is in use by pid {holder.pid}")
        assert tree_state(out) == before
    finally:
        holder.kill()
        holder.wait()
    cfg = EvalConfig("intentions", synthetic_n=10, size=(32, 24), out=str(out))
    assert run_eval(cfg, engine=Scripted(lambda p, i: "A"), progress=False)["n"] == 1  # free again


def test_bad_images_are_found_before_step_1_or_skipped(capsys, data, tmp_path):
    d = tmp_path / "d"
    shutil.copytree(data, d)
    (d / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    Image.new("RGB", (402, 2)).save(d / "wide.png")
    rows = [json.loads(x) for x in (d / "train.jsonl").read_text().splitlines()]
    write_jsonl(d / "train.jsonl", rows[:2] + [dict(rows[2], image="broken.png"), dict(rows[3], image="wide.png")]
                + rows[4:])
    out = tmp_path / "r"
    one_line_error(*cli(capsys, *train_args(d, out))[::2], f"{d / 'train.jsonl'}:3: {d / 'broken.png'}: cannot read")
    assert not (out / "metrics.jsonl").exists()
    write_jsonl(d / "val.jsonl", [dict(rows[0], image="wide.png")])
    one_line_error(*cli(capsys, *train_args(d, out, "--skip-bad", "--val-data", str(d / "val.jsonl")))[::2],
                   "--val-data: no usable rows (1 bad rows skipped)")
    one_line_error(*cli(capsys, *train_args(d, out, "--skip-bad", "--val-data", str(d / "nope.jsonl")))[::2],
                   "--val-data " + str(d / "nope.jsonl") + ": file not found")
    assert not (out / "metrics.jsonl").exists()
    code, stdout, err = cli(capsys, *train_args(d, out, "--skip-bad", "--steps", "1"))
    assert code == 0 and "skipped 2 bad rows" in err, err
    assert json.loads(stdout)["skipped_rows"] == 2


def test_non_finite_steps_are_skipped_then_stop_the_run(capsys, data, tmp_path):
    out = tmp_path / "r"
    code, _, err = cli(capsys, *train_args(data, out, "--lr", "1e30", "--steps", "5", "--max-bad-steps", "2"))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 2, err
    assert lines[0].startswith("edgevr train: warning: step 2: not finite (") and "step skipped (1 in a row" in lines[0]
    assert lines[1].startswith("edgevr: error: step 3: not finite for 2 steps in a row") and "nothing saved" in lines[1]
    assert not (out / "reasoner").exists() and not (out / "summary.json").exists()
    text = (out / "metrics.jsonl").read_text()
    assert "NaN" not in text and "Infinity" not in text and [json.loads(x)["step"] for x in text.splitlines()] == [1]
    # a run that ends on skipped steps saves nothing either (its weights give them)
    code, _, err = cli(capsys, *train_args(data, out, "--lr", "1e30", "--steps", "3"))
    assert code == 2 and err.strip().splitlines()[-1].startswith("edgevr: error: the run ended on 2 skipped "
                                                                 "non-finite step(s)"), err
    assert not (out / "reasoner").exists()


# --- evaluation ----------------------------------------------------------------------------------------------------
def test_eval_resume_keys_records_by_item_content(capsys, tmp_path):
    first = EvalConfig("intentions", synthetic_n=40, size=(48, 32), out=str(tmp_path / "syn"))
    run_eval(first, engine=Scripted(lambda p, i: "A"), progress=False)
    data = tmp_path / "syn" / "data" / "test.jsonl"
    rows = [json.loads(x) for x in data.read_text().splitlines()]
    assert len(rows) == 4
    cfg = EvalConfig("intentions", data=str(data), out=str(tmp_path / "r"))
    run_eval(cfg, engine=Scripted(lambda p, i: "A"), progress=False)
    capsys.readouterr()
    before = {r["key"]: r for r in records(tmp_path / "r")}
    assert len(before) == 4

    edited = dict(rows[1], question="Who is in a hurry?")
    write_jsonl(data, [rows[3], rows[2], edited, rows[0]])  # reordered, one row changed
    again = Scripted(lambda p, i: "B")
    s = run_eval(cfg, resume=True, engine=again, progress=False)
    assert len(again.calls) == 1 and "Who is in a hurry?" in again.calls[0][1]
    assert capsys.readouterr().err.strip() == ("edgevr eval: --resume: 3 records reused (3 moved in the data), "
                                               "1 items to run, 1 stale records dropped (changed, removed or torn)")
    recs = records(tmp_path / "r")
    assert s["n"] == 4 and len(recs) == 4 and len({r["key"] for r in recs}) == 4
    assert {r["id"]: r["raw"] for r in recs} == {"line 1": "A", "line 2": "A", "line 4": "A", "line 3": "B"}
    for r in recs:  # a reused record is the old one, at its new place
        if r["raw"] == "A":
            assert {k: v for k, v in r.items() if k != "id"} == {k: v for k, v in before[r["key"]].items() if k != "id"}

    # an image whose bytes change is another item, even under the same path and text
    img = data.parent / rows[0]["image"]
    random_image(7, (48, 32)).save(img)
    again = Scripted(lambda p, i: "C")
    run_eval(cfg, resume=True, engine=again, progress=False)
    assert len(again.calls) == 1 and {r["id"]: r["raw"] for r in records(tmp_path / "r")}["line 4"] == "C"


def test_eval_skip_bad_counts_undecodable_and_extreme_images(tmp_path):
    Image.new("RGB", (16, 12), (90, 90, 90)).save(tmp_path / "ok.png")
    (tmp_path / "broken.png").write_bytes(b"GIF89a nope")
    Image.new("RGB", (2, 500)).save(tmp_path / "tall.png")
    good = {"image": "ok.png", "question": "What is the person doing?", "options": ["a", "b", "c", "d"], "answer": 2}
    data = write_jsonl(tmp_path / "d.jsonl", [good, dict(good, image="broken.png"), dict(good, image="tall.png")])
    cfg = EvalConfig("intentions", data=str(data), out=str(tmp_path / "r"))
    with pytest.raises(EdgevrError, match=f"{data}:2"):
        run_eval(cfg, engine=Scripted(lambda p, i: "C"), progress=False)
    cfg.skip_bad = True
    s = run_eval(cfg, engine=Scripted(lambda p, i: "C"), progress=False)
    assert s["n"] == 1 and s["skipped"] == 2 and s["accuracy"] == 1.0
    assert "extreme aspect ratio" in [r for r in records(tmp_path / "r") if r.get("bad")][1]["bad"]


def test_lock_file_names_the_holder_and_is_released(tmp_path):
    from edgevr.files import DirInUse, lock_dir

    with lock_dir(tmp_path / "x"):
        assert (tmp_path / "x" / ".lock").read_text().strip() == str(os.getpid())
        with pytest.raises(DirInUse, match=f"in use by pid {os.getpid()}"):
            with lock_dir(tmp_path / "x"):
                pass
    with lock_dir(tmp_path / "x"):
        pass
