"""`edgevr run`: its JSON, and every bad input as one line on stderr with exit code 2."""

import json
import subprocess
import sys

import pytest
from conftest import random_image

from edgevr.cli import main


@pytest.fixture
def frame(tmp_path):
    p = tmp_path / "frame.png"
    random_image(0, (96, 64)).save(p)
    return p


def run(capsys, *args):
    code = main(["run", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_run_json(capsys, frame):
    code, out, err = run(capsys, "--model", "tiny-qwen2.5-vl", "--image", str(frame), "--prompt", "Who waits?",
                         "--max-new-tokens", "4", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert set(res) >= {"answer", "tokens", "mode", "model", "reasoner", "timings_ms"}
    assert res["mode"] == "loop" and len(res["tokens"]) <= 4 and isinstance(res["answer"], str)
    assert {"vision", "pass1", "reasoner+reencode", "pass2", "decode"} <= set(res["timings_ms"])


@pytest.mark.parametrize("mode", ["baseline", "naive", "adaptive"])
def test_run_modes_and_options(capsys, frame, mode):
    code, out, err = run(capsys, "--model", "tiny-gemma3", "--image", str(frame), "--prompt", "Q?", "--mode", mode,
                         "--order", "prompt_first", "--max-new-tokens", "3", "--json")
    assert code == 0, err
    assert json.loads(out)["mode"] == mode


def _one_line_error(code, err, needle):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("edgevr: error:") and needle in lines[0], err
    assert "Traceback" not in err


def test_missing_image(capsys, tmp_path):
    _one_line_error(*run(capsys, "--image", str(tmp_path / "nope.png"), "--prompt", "Q")[::2], "not found")


def test_zero_byte_image(capsys, tmp_path):
    (tmp_path / "z.png").write_bytes(b"")
    _one_line_error(*run(capsys, "--image", str(tmp_path / "z.png"), "--prompt", "Q")[::2], "empty")


def test_corrupt_image(capsys, tmp_path, frame):
    bad = tmp_path / "bad.png"
    bad.write_bytes(frame.read_bytes()[:40])
    _one_line_error(*run(capsys, "--image", str(bad), "--prompt", "Q")[::2], "cannot read image")


@pytest.mark.parametrize("mode", ["L", "RGBA", "CMYK", "P"])
def test_non_rgb_images_work(capsys, tmp_path, mode):
    p = tmp_path / ("img.jpg" if mode == "CMYK" else "img.png")
    random_image(1, (64, 48)).convert(mode).save(p)
    code, out, err = run(capsys, "--image", str(p), "--prompt", "Q", "--max-new-tokens", "2", "--json")
    assert code == 0, err


def test_huge_image_is_resized_with_a_warning(capsys, tmp_path):
    from PIL import Image

    p = tmp_path / "huge.png"
    Image.new("RGB", (5000, 300), (20, 40, 60)).save(p)
    code, out, err = run(capsys, "--image", str(p), "--prompt", "Q", "--max-new-tokens", "2", "--json")
    assert code == 0, err
    assert "edgevr: warning:" in err and "downscaled" in err


def test_empty_prompt(capsys, frame):
    _one_line_error(*run(capsys, "--image", str(frame), "--prompt", "   ")[::2], "prompt is empty")


def test_prompt_longer_than_context(capsys, frame):
    _one_line_error(*run(capsys, "--image", str(frame), "--prompt", "word " * 1000)[::2], "too long")


def test_unknown_preset(capsys, frame):
    _one_line_error(*run(capsys, "--model", "tiny-llama-9000", "--image", str(frame), "--prompt", "Q")[::2],
                    "neither a preset")


def test_incomplete_checkpoint_dir(capsys, tmp_path, frame):
    ck = tmp_path / "ckpt"
    ck.mkdir()
    _one_line_error(*run(capsys, "--model", str(ck), "--image", str(frame), "--prompt", "Q")[::2], "no config.json")
    (ck / "config.json").write_text(json.dumps({"model_type": "qwen2_5_vl"}))
    _one_line_error(*run(capsys, "--model", str(ck), "--image", str(frame), "--prompt", "Q")[::2], "safetensors")


def test_real_checkpoint_dir_round_trip(capsys, tmp_path, frame):
    from edgevr.backbones.load import load_preset

    model, tok, _, _ = load_preset("tiny-qwen2.5-vl")
    model.save_pretrained(tmp_path / "ck")
    tok.save_pretrained(tmp_path / "ck")
    args = ["--image", str(frame), "--prompt", "Q?", "--max-new-tokens", "3", "--json", "--reasoner", "random:0"]
    code, out, err = run(capsys, "--model", str(tmp_path / "ck"), *args)
    assert code == 0, err
    code2, out2, _ = run(capsys, "--model", "tiny-qwen2.5-vl", *args)
    assert json.loads(out)["tokens"] == json.loads(out2)["tokens"]


def test_reasoner_for_another_backbone(capsys, tmp_path, frame):
    from conftest import tiny_backbone

    from edgevr.reasoner import resolve_reasoner

    resolve_reasoner("random:0", tiny_backbone("tiny-gemma3")).save(tmp_path / "r")
    _one_line_error(*run(capsys, "--model", "tiny-qwen2.5-vl", "--reasoner", str(tmp_path / "r"), "--image",
                         str(frame), "--prompt", "Q")[::2], "built for backbone 'gemma3'")


def test_python_m_entry_point_exits_2_without_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "edgevr", "run", "--image", str(tmp_path / "x.png"), "--prompt", "Q"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "edgevr: error:" in p.stderr
