"""What edgevr refuses: one row per bad input (issue 10). Each is one line on stderr starting `edgevr: error:`,
exit code 2, no traceback, and nothing written or changed."""

import hashlib
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import random_image, tiny_backbone
from export_fixtures import artifact
from PIL import Image

from edgevr.cli import main, printable
from edgevr.deploy import DeployEngine, load_manifest
from edgevr.deploy.artifact import DIGEST, manifest_digest, seal
from edgevr.errors import EdgevrError

ROOT = Path(__file__).resolve().parents[1]


def one_line_error(code, err, needle):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("edgevr: error:") and needle in lines[0], err
    assert "Traceback" not in err


def cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def tree_state(root: Path) -> dict:
    """Every path under root with its content hash (symlinks by target): to show nothing was written."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = ("link", str(p.readlink())) if p.is_symlink() else \
            hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    p = tmp_path_factory.mktemp("img") / "frame.png"
    random_image(0, (96, 64)).save(p)
    return p


# --- artifacts ---------------------------------------------------------------------------------------------------
@pytest.fixture
def art(tmp_path):
    dst = tmp_path / "art"
    shutil.copytree(artifact("tiny-qwen2.5-vl"), dst, symlinks=True)
    return dst


def edit(fn):
    """Edit manifest.json in place, leaving manifest.sha256 as it was (a hand edit)."""
    def apply(a):
        m = json.loads((a / "manifest.json").read_text())
        fn(m)
        (a / "manifest.json").write_text(json.dumps(m, indent=2))
    return apply


def resealed(fn):
    """Edit manifest.json and rewrite manifest.sha256 to match: only the schema can catch it."""
    def apply(a):
        m = json.loads((a / "manifest.json").read_text())
        fn(m)
        (a / "manifest.json").write_text(json.dumps(m, indent=2))
        (a / DIGEST).write_text(manifest_digest(m) + "\n")
    return apply


def _set(path, value):
    def fn(m):
        *keys, last = path.split(".")
        d = m
        for k in keys:
            d = d[k]
        d[last] = value
    return fn


def _symlink_out(a):
    outside = a.parent / "outside.json"
    shutil.copy(a / "tokenizer.json", outside)
    (a / "tokenizer.json").unlink()
    (a / "tokenizer.json").symlink_to(outside)


def _nan_in_manifest(a):
    text = (a / "manifest.json").read_text()
    (a / "manifest.json").write_text(text.replace('"rescale_factor": 0.00392156862745098', '"rescale_factor": NaN'))


def _failed(m):
    m["validation"].update(passed=False, failures=["token agreement 0.500 < 0.900"])


def rehashed(fn):
    """Change the artifact's files and re-seal it (the exporter's own writer): only the load-time checks can catch it."""
    def apply(a):
        fn(a)
        seal(a, json.loads((a / "manifest.json").read_text()))
    return apply


def _poison(name, key=None):
    def fn(a):
        if name.endswith(".npz"):
            with np.load(a / name) as f:
                arrays = {k: f[k].copy() for k in f.files}
            arrays[key].flat[0] = np.nan
            np.savez(a / name, **arrays)
        else:
            table = np.load(a / name)
            table[3, 1] = np.inf
            np.save(a / name, table)
    return fn


MODIFIED = "manifest.json does not match manifest.sha256"
ARTIFACT_ROWS = [
    # issue 10 item 1: the manifest is covered by the integrity check
    ("order", edit(lambda m: (_set("order", "prompt_first")(m), _set("reasoner.order", "prompt_first")(m))), MODIFIED),
    ("ablation", edit(_set("ablation", "no_original")), MODIFIED),
    ("image_mean", edit(_set("preprocess.image_mean", [0.0, 0.0, 0.0])), MODIFIED),
    ("span_prefix", edit(_set("sequence.span_prefix", "")), MODIFIED),
    ("eos_ids", edit(_set("backbone.eos_ids", [0])), MODIFIED),
    ("max_positions", edit(_set("sequence.max_positions", 100000)), MODIFIED),
    ("passed flipped", lambda a: (resealed(_failed)(a), edit(_set("validation.passed", True))(a)), MODIFIED),
    ("n_kv_heads", edit(_set("backbone.n_kv_heads", 4)), MODIFIED),
    ("no digest", lambda a: (a / DIGEST).unlink(), "no manifest.sha256"),
    ("garbage digest", lambda a: (a / DIGEST).write_text("zz\n"), MODIFIED),
    ("empty digest", lambda a: (a / DIGEST).write_bytes(b""), MODIFIED),
    # paths stay inside the artifact
    ("path ..", edit(_set("files.tokenizer", "../x/tokenizer.json")), "plain relative path inside the artifact"),
    ("absolute path", resealed(_set("files.tokenizer", "/etc/passwd")), "plain relative path inside the artifact"),
    ("sha256 key ..", resealed(lambda m: m["sha256"].update({"../x": "0" * 64})), "plain relative path"),
    ("symlink out", _symlink_out, "resolves outside the artifact"),
    ("manifest symlink", lambda a: ((a / "m.json").write_text((a / "manifest.json").read_text()),
                                    (a / "manifest.json").unlink(), (a / "manifest.json").symlink_to("m.json")),
     "must be plain files, not symlinks"),
    # the schema (a matching digest does not make a bad manifest good)
    ("order enum", resealed(_set("order", "sideways")), "order must be one of image_first, prompt_first"),
    ("ablation enum", resealed(_set("ablation", "no_reasoner")), "ablation must be one of"),
    ("dims a string", resealed(_set("backbone.llm_width", "64")), "backbone.llm_width must be an integer"),
    ("dims negative", resealed(_set("backbone.vision_width", -64)), "backbone.vision_width must be in [1,"),
    ("dims a bool", resealed(_set("backbone.n_layers", True)), "backbone.n_layers must be an integer"),
    ("eos a string", resealed(_set("backbone.eos_ids", ["258"])), "backbone.eos_ids[0] must be an integer"),
    ("eos empty", resealed(_set("backbone.eos_ids", [])), "backbone.eos_ids must be a non-empty list"),
    ("eos out of vocab", resealed(_set("backbone.eos_ids", [10 ** 6])), "backbone.eos_ids[0] must be in"),
    ("image token", resealed(_set("backbone.image_token_id", -1)), "backbone.image_token_id must be in"),
    ("mrope missing", resealed(lambda m: m["backbone"].pop("mrope")), "backbone.mrope is missing"),
    ("window a string", resealed(_set("backbone.sliding_window", "16")), "backbone.sliding_window must be an integer"),
    ("mean of 2", resealed(_set("preprocess.image_mean", [0.5, 0.5])), "image_mean must be a list of 3"),
    ("mean a string", resealed(_set("preprocess.image_mean", ["a", 0.5, 0.5])), "image_mean[0] must be a finite"),
    ("std zero", resealed(_set("preprocess.image_std", [0.0, 1.0, 1.0])), "image_std[0] must be > 0"),
    ("NaN", _nan_in_manifest, "not valid JSON (NaN is not allowed)"),
    ("preprocess kind", resealed(_set("preprocess.kind", "gemma")), "preprocess.kind 'gemma' does not fit"),
    ("preprocess key", resealed(_set("preprocess.evil", 1)), "preprocess has unknown keys: evil"),
    ("max_pixels < min", resealed(_set("preprocess.max_pixels", 10)), "preprocess.max_pixels must be in"),
    ("span a number", resealed(_set("sequence.span_prefix", 5)), "sequence.span_prefix must be a string"),
    ("placeholder empty", resealed(_set("sequence.placeholder", "")), "sequence.placeholder must be a non-empty"),
    ("max_positions", resealed(_set("sequence.max_positions", -3)), "sequence.max_positions must be in"),
    ("template var", resealed(lambda m: m["sequence"]["template_vars"].update(messages="x")), "template_vars"),
    ("reasoner no_mlp", resealed(_set("reasoner.no_mlp", True)), "reasoner.no_mlp is true but the ablation"),
    ("reasoner dims", resealed(_set("reasoner.llm_width", 32)), "reasoner.llm_width 32 does not match"),
    ("reasoner dropped", resealed(_set("reasoner", None)), "manifest field reasoner is missing"),
    ("version a string", resealed(_set("version", "1")), "manifest version '1' is not supported"),
    ("file role", resealed(_set("files.evil", "tokenizer.json")), "files.evil is not a file role"),
    ("bad sha256", resealed(lambda m: m["sha256"].update({"tokenizer.json": "zz"})), "64-digit hex"),
    ("not an object", lambda a: (a / "manifest.json").write_text("[1, 2]"), "not an edgevr artifact manifest"),
    ("pass2_layout enum", resealed(_set("pass2_layout", "sideways")), "pass2_layout must be one of user_turn, suffix"),
    ("pass2_layout edited", edit(_set("pass2_layout", "suffix")), MODIFIED),
    # semantic checks at load (issue 24 item 6): a re-sealed artifact is still checked for what it holds
    ("reasoner NaN", rehashed(_poison("reasoner.npz", "w1")), "reasoner.npz holds non-finite weights (NaN or inf) in w1"),
    ("embeddings inf", rehashed(_poison("embed_tokens.npy")), "embed_tokens.npy holds non-finite embeddings"),
    ("reasoner order", resealed(_set("reasoner.order", "prompt_first")),
     "reasoner.order 'prompt_first' does not match the manifest's order 'image_first'"),
    ("image token id", resealed(_set("backbone.image_token_id", 5)), "backbone.image_token_id 5 is not the tokenizer's"),
    ("patch size", resealed(_set("preprocess.patch_size", 16)), "pixel values 1176 != 1536"),
    ("merge size", resealed(_set("preprocess.merge_size", 4)), "preprocess.merge_size 4 does not match backbone"),
    ("mrope flipped", resealed(_set("backbone.mrope", False)), "backbone.mrope is false but decoder.onnx takes rank-3"),
    ("template raises", rehashed(lambda a: (a / "chat_template.jinja").write_text("{{ raise_exception('broken') }}")),
     "chat_template.jinja does not render: TemplateError: broken"),
    # validation.passed must be true to run (issue 10 item 3, run side)
    ("gate failed", resealed(_failed), "failed its export validation (token agreement 0.500 < 0.900)"),
    ("no report", resealed(lambda m: m.pop("validation")), "has no validation report"),
]


@pytest.mark.parametrize("breakage, message", [r[1:] for r in ARTIFACT_ROWS], ids=[r[0] for r in ARTIFACT_ROWS])
def test_a_bad_artifact_is_refused(capsys, art, frame, breakage, message):
    breakage(art)
    before = tree_state(art.parent)
    with pytest.raises(EdgevrError, match=None) as e:
        DeployEngine(art)
    assert message in str(e.value) and "\n" not in str(e.value)
    one_line_error(*cli(capsys, "run", "--backend", "onnx", "--artifact", str(art), "--image", str(frame),
                        "--prompt", "Q?", "--max-new-tokens", "2")[::2], message)
    assert tree_state(art.parent) == before


def test_the_intact_artifact_runs_and_seal_round_trips(capsys, art, frame):
    args = ["run", "--backend", "onnx", "--image", str(frame), "--prompt", "Q?", "--max-new-tokens", "2", "--json"]
    code, out, err = cli(capsys, *args, "--artifact", str(art))
    assert code == 0, err
    m = json.loads((art / "manifest.json").read_text())
    m["edgevr_version"] = "resealed"
    seal(art, m)  # the exporter's writer: manifest + digest, re-hashing the files
    assert load_manifest(art)["edgevr_version"] == "resealed"
    assert cli(capsys, *args, "--artifact", str(art))[0] == 0
    assert sorted(p.name for p in art.iterdir() if p.name.startswith(".")) == []  # no temp files left


def test_seal_refuses_a_bad_manifest_and_writes_nothing(art):
    m = json.loads((art / "manifest.json").read_text())
    before = tree_state(art)
    for bad, message in [(dict(m, order="sideways"), "order must be one of"),
                         (dict(m, validation=dict(m["validation"], max_dlogits=math.nan)),
                          "validation.max_dlogits is not a finite number")]:
        with pytest.raises(EdgevrError, match=message):
            seal(art, bad)
        assert tree_state(art) == before


# --- checkpoint directories ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from edgevr.backbones.load import load_preset

    model, tok, ip, _ = load_preset("tiny-qwen2.5-vl")
    d = tmp_path_factory.mktemp("ck") / "ck"
    model.save_pretrained(d)
    tok.save_pretrained(d)
    ip.save_pretrained(d)
    return d


def _weights(fn):
    def apply(d):
        from safetensors.torch import load_file, save_file

        sd = load_file(d / "model.safetensors")
        save_file(fn(sd), d / "model.safetensors", metadata={"format": "pt"})
    return apply


MLP = "model.language_model.layers.1.mlp.down_proj.weight"  # the model's name for it
MLP_FILE = "model.layers.1.mlp.down_proj.weight"  # the name in the saved file (the checkpoint's own layout)


def _config(fn):
    def apply(d):
        c = json.loads((d / "config.json").read_text())
        fn(c)
        (d / "config.json").write_text(json.dumps(c))
    return apply


def _pickle_only(d):
    from safetensors.torch import load_file

    torch.save(load_file(d / "model.safetensors"), d / "pytorch_model.bin")
    (d / "model.safetensors").unlink()


CHECKPOINT_ROWS = [
    ("missing tensor", _weights(lambda sd: {k: v for k, v in sd.items() if k != MLP_FILE}), "1 tensors missing (e.g. "
     f"{MLP})"),
    ("unexpected tensor", _weights(lambda sd: {**sd, "bogus.weight": torch.zeros(3)}), "1 unexpected (e.g. bogus"),
    ("shape mismatch", _weights(lambda sd: {**sd, MLP_FILE: torch.zeros(65, 128)}),
     f"weights do not match config.json: {MLP} (checkpoint 65x128, config 64x128)"),
    ("config dims", _config(lambda c: c["text_config"].update(hidden_size=128)), "weights do not match config.json"),
    ("NaN weight", _weights(lambda sd: {**sd, MLP_FILE: torch.full_like(sd[MLP_FILE], math.nan)}),
     f"weight {MLP} has NaN"),
    ("inf weight", _weights(lambda sd: {**sd, MLP_FILE: torch.full_like(sd[MLP_FILE], math.inf)}),
     "has NaN or infinite"),
    ("truncated", lambda d: (d / "model.safetensors").write_bytes((d / "model.safetensors").read_bytes()[:4096]),
     "model.safetensors is not a valid safetensors file"),
    ("pickle renamed", lambda d: torch.save({"x": torch.zeros(2)}, d / "model.safetensors"),
     "model.safetensors is not a valid safetensors file"),
    ("zero bytes", lambda d: (d / "model.safetensors").write_bytes(b""), "is not a safetensors file (0 bytes)"),
    ("pickle only", _pickle_only, "only pickled weights (pytorch_model.bin); edgevr never unpickles"),
    ("missing shard", lambda d: (d / "model.safetensors.index.json").write_text(json.dumps(
        {"weight_map": {MLP: "model-00002-of-00002.safetensors"}})), "shard model-00002-of-00002.safetensors"),
    ("model_type", _config(lambda c: c.update(model_type="llama")), "model_type 'llama' is not supported"),
    ("model_type clash", _config(lambda c: c.update(model_type="gemma3")), "says model_type 'gemma3' but"),
    ("config a list", lambda d: (d / "config.json").write_text("[]"), "config.json must be a JSON object"),
    ("config garbage", lambda d: (d / "config.json").write_text("{"), "config.json is not valid JSON"),
    ("config value", _config(lambda c: c["text_config"].update(hidden_size="abc")), "could not be loaded"),
    ("tokenizer garbage", lambda d: (d / "tokenizer.json").write_text("{garbage"), "tokenizer could not be loaded"),
    ("tokenizer wrong", lambda d: (d / "tokenizer.json").write_text('{"a": 1}'), "tokenizer could not be loaded"),
    ("preprocessor garbage", lambda d: (d / "preprocessor_config.json").write_text("{"),
     "preprocessor_config.json is not valid JSON"),
    ("preprocessor list", lambda d: (d / "preprocessor_config.json").write_text("[1]"), "must be a JSON object"),
    ("preprocessor value", lambda d: (d / "preprocessor_config.json").write_text('{"min_pixels": -5}'),
     "min_pixels must be a positive integer"),
    ("preprocessor size", lambda d: (d / "preprocessor_config.json").write_text('{"size": "big"}'),
     "size must be an object"),
    ("preprocessor std", lambda d: (d / "preprocessor_config.json").write_text('{"image_std": [0, 1, 1]}'),
     "image_std must be a list of 3 finite numbers > 0"),
]


@pytest.mark.parametrize("breakage, message", [r[1:] for r in CHECKPOINT_ROWS], ids=[r[0] for r in CHECKPOINT_ROWS])
def test_a_bad_checkpoint_dir_is_refused(capsys, tmp_path, checkpoint, frame, breakage, message):
    d = tmp_path / "ck"
    shutil.copytree(checkpoint, d)
    breakage(d)
    before = tree_state(d)
    one_line_error(*cli(capsys, "run", "--model", str(d), "--image", str(frame), "--prompt", "Q?")[::2], message)
    assert tree_state(d) == before


def test_the_intact_checkpoint_loads(capsys, checkpoint, frame):
    code, _, err = cli(capsys, "run", "--model", str(checkpoint), "--image", str(frame), "--prompt", "Q?",
                       "--max-new-tokens", "2", "--json", "--reasoner", "random:0")
    assert code == 0 and err == "", err  # no load report, no progress bars


def test_a_checkpoint_never_runs_with_an_implicit_random_reasoner(capsys, checkpoint, frame):
    code, _, err = cli(capsys, "run", "--model", str(checkpoint), "--image", str(frame), "--prompt", "Q?",
                       "--max-new-tokens", "2")
    assert code == 2 and "is a checkpoint: pass --reasoner DIR" in err and len(err.strip().splitlines()) == 1
    # the plain model runs no reasoner, so it needs none (issue 24 item 8)
    code, out, err = cli(capsys, "run", "--model", str(checkpoint), "--image", str(frame), "--prompt", "Q?",
                         "--max-new-tokens", "2", "--mode", "baseline", "--json")
    assert code == 0, err
    assert json.loads(out)["reasoner"] is None


def test_run_json_names_the_reasoner_it_resolved(capsys, frame):
    code, out, err = cli(capsys, "run", "--model", "tiny-qwen2.5-vl", "--image", str(frame), "--prompt", "Q?",
                         "--max-new-tokens", "2", "--json")
    assert code == 0, err
    assert json.loads(out)["reasoner"] == "random:0"  # auto, resolved for a random preset
    code, out, err = cli(capsys, "run", "--image", str(frame), "--prompt", "Q?", "--max-new-tokens", "2", "--json")
    assert code == 0, err
    assert json.loads(out)["reasoner"].endswith("mini-social/reasoner")  # the shipped model's own


@pytest.mark.parametrize("flags, names", [
    (["--order", "prompt_first"], "--order"), (["--reasoner", "random:3"], "--reasoner"),
    (["--dtype", "bf16"], "--dtype"), (["--model", "tiny-gemma3"], "--model"),
    (["--quant", "torch-int8", "--seed", "4"], "--quant, --seed"), (["--ablation", "no_mlp"], "--ablation")])
def test_the_onnx_backend_refuses_flags_it_cannot_honour(capsys, frame, flags, names):
    art = artifact("tiny-qwen2.5-vl")
    one_line_error(*cli(capsys, *RUN_ONNX(art, frame), *flags)[::2], f"{names} cannot apply to it")
    code, out, err = cli(capsys, *RUN_ONNX(art, frame), "--order", "image_first", "--json")  # what it was made for
    assert code == 0, err


def RUN_ONNX(art, frame):
    return ["run", "--backend", "onnx", "--artifact", str(art), "--image", str(frame), "--prompt", "Q?",
            "--max-new-tokens", "2"]


# --- reasoners and LoRA adapters -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reasoner_dir(tmp_path_factory):
    from edgevr.reasoner import resolve_reasoner

    bb = tiny_backbone("tiny-qwen2.5-vl")
    d = tmp_path_factory.mktemp("r") / "r"
    resolve_reasoner("random:0", bb).save(d)
    bb.add_lora()
    bb.peft_model.save_pretrained(str(d.parent / "lora"))  # kept aside: rows put it into their copy
    return d


def _json(**update):
    def apply(d):
        (d / "reasoner.json").write_text(json.dumps({**json.loads((d / "reasoner.json").read_text()), **update}))
    return apply


def _rweights(fn):
    def apply(d):
        from safetensors.torch import load_file, save_file

        save_file(fn(load_file(d / "reasoner.safetensors")), d / "reasoner.safetensors")
    return apply


REASONER_ROWS = [
    ("a list", lambda d: (d / "reasoner.json").write_text("[64, 64]"), [],
     "reasoner.json must be a JSON object, got list"),
    ("garbage", lambda d: (d / "reasoner.json").write_text("{"), [], "reasoner.json is invalid"),
    ("string dims", _json(llm_width="64"), [], "llm_width must be an integer, got '64'"),
    ("negative hidden", _json(hidden=-1), [], "hidden must be in [0,"),
    ("dropout 5", _json(dropout=5), [], "dropout must be a number in [0, 1), got 5"),
    ("version '2'", _json(version="2"), [], "version must be a positive integer, got '2'"),
    ("version 2", _json(version=2), [], "format version 2 is newer than this edgevr"),
    ("unknown backbone", _json(backbone="llama"), [], "backbone 'llama' is not a known backbone"),
    ("huge dims", _json(llm_width=10 ** 9), [], "llm_width must be in [1, 65536]"),
    ("missing key", lambda d: (d / "reasoner.json").write_text('{"backbone": "qwen2_5_vl"}'), [],
     "llm_width is missing"),
    ("no_mlp a string", _json(no_mlp="yes"), [], "no_mlp must be true or false"),
    ("order enum", _json(order="sideways"), [], "order must be one of"),
    ("NaN weights", _rweights(lambda sd: {**sd, "w1.weight": torch.full_like(sd["w1.weight"], math.nan)}), [],
     "tensor w1.weight has NaN or infinite values"),
    ("inf weights", _rweights(lambda sd: {**sd, "unmerge.bias": torch.full_like(sd["unmerge.bias"], -math.inf)}),
     [], "tensor unmerge.bias has NaN or infinite"),
    ("missing tensor", _rweights(lambda sd: {k: v for k, v in sd.items() if k != "w2.bias"}), [],
     "weights do not match reasoner.json (w2.bias: file absent"),
    ("int tensor", _rweights(lambda sd: {**sd, "w2.bias": sd["w2.bias"].long()}), [], "not floating point"),
    ("truncated", lambda d: (d / "reasoner.safetensors").write_bytes(b"x" * 100), [],
     "reasoner.safetensors is not a valid safetensors file"),
    ("no_mlp json, no ablation", _json(no_mlp=True), [], "was trained without the gated MLP"),
    ("MLP under no_mlp", lambda d: None, ["--ablation", "no_mlp"], "the no_mlp ablation needs one trained without"),
]


def _lora(fn):
    def apply(d):
        shutil.copytree(d.parent.parent / "lora", d / "lora")
        fn(d / "lora")
    return apply


def _adapter_json(text):
    return _lora(lambda a: (a / "adapter_config.json").write_text(text))


def _adapter_cfg(**update):
    return _lora(lambda a: (a / "adapter_config.json").write_text(
        json.dumps({**json.loads((a / "adapter_config.json").read_text()), **update})))


def _adapter_pickle(a):
    from safetensors.torch import load_file

    torch.save(load_file(a / "adapter_model.safetensors"), a / "adapter_model.bin")
    (a / "adapter_model.safetensors").unlink()


def _adapter_nan(a):
    from safetensors.torch import load_file, save_file

    sd = load_file(a / "adapter_model.safetensors")
    k = sorted(sd)[0]
    save_file({**sd, k: torch.full_like(sd[k], math.nan)}, a / "adapter_model.safetensors")


ADAPTER_ROWS = [
    ("config without weights", _lora(lambda a: (a / "adapter_model.safetensors").unlink()),
     "no adapter_model.safetensors"),
    ("pickled adapter", _lora(_adapter_pickle), "only pickled weights (adapter_model.bin)"),
    ("garbage config", _adapter_json("{not json"), "adapter_config.json is not valid JSON"),
    ("config a list", _adapter_json("[]"), "adapter_config.json must be a JSON object"),
    ("peft_type", _adapter_cfg(peft_type="PROMPT_TUNING"), "peft_type must be 'LORA'"),
    ("r a string", _adapter_cfg(r="8"), "r must be a positive integer, got '8'"),
    ("r zero", _adapter_cfg(r=0), "r must be a positive integer, got 0"),
    ("alpha", _adapter_cfg(lora_alpha=-1), "lora_alpha must be a positive number"),
    ("dropout", _adapter_cfg(lora_dropout=5), "lora_dropout must be in [0, 1)"),
    ("target_modules", _adapter_cfg(target_modules=5), "target_modules must be"),
    ("NaN adapter", _lora(_adapter_nan), "has NaN or infinite values"),
    ("truncated adapter", _lora(lambda a: (a / "adapter_model.safetensors").write_bytes(b"\x08" + b"\0" * 20)),
     "adapter_model.safetensors is not a valid safetensors file"),
    ("empty lora dir", lambda d: (d / "lora").mkdir(), "no adapter_config.json"),
]


@pytest.mark.parametrize("breakage, extra, message",
                         [r[1:] for r in REASONER_ROWS] + [(r[1], [], r[2]) for r in ADAPTER_ROWS],
                         ids=[r[0] for r in REASONER_ROWS] + ["lora: " + r[0] for r in ADAPTER_ROWS])
def test_a_bad_reasoner_dir_is_refused(capsys, tmp_path, reasoner_dir, frame, breakage, extra, message):
    d = tmp_path / "x" / "r"
    d.parent.mkdir()
    shutil.copytree(reasoner_dir, d)
    shutil.copytree(reasoner_dir.parent / "lora", tmp_path / "lora")  # where _lora rows find it
    breakage(d)
    before = tree_state(d)
    one_line_error(*cli(capsys, "run", "--model", "tiny-qwen2.5-vl", "--reasoner", str(d), "--image", str(frame),
                        "--prompt", "Q?", *extra)[::2], message)
    assert tree_state(d) == before


@pytest.mark.parametrize("row", ADAPTER_ROWS, ids=[r[0] for r in ADAPTER_ROWS])
def test_a_bad_adapter_leaves_the_backbone_unchanged(tmp_path, reasoner_dir, row):
    from edgevr.checks import check_adapter_dir
    from edgevr.reasoner import resolve_reasoner

    d = tmp_path / "x" / "r"
    d.parent.mkdir()
    shutil.copytree(reasoner_dir, d)
    shutil.copytree(reasoner_dir.parent / "lora", tmp_path / "lora")
    row[1](d)
    with pytest.raises(EdgevrError, match=None) as e:
        check_adapter_dir(d / "lora")
    assert row[2] in str(e.value)
    bb = tiny_backbone("tiny-qwen2.5-vl")
    with pytest.raises(EdgevrError):
        resolve_reasoner(str(d), bb)
    assert bb.peft_model is None


def test_a_good_adapter_loads(tmp_path, reasoner_dir):
    from edgevr.checks import check_adapter_dir
    from edgevr.reasoner import resolve_reasoner

    d = tmp_path / "r"
    shutil.copytree(reasoner_dir, d)
    shutil.copytree(reasoner_dir.parent / "lora", d / "lora")
    assert check_adapter_dir(d / "lora") == d / "lora"
    bb = tiny_backbone("tiny-qwen2.5-vl")
    resolve_reasoner(str(d), bb, no_mlp=False, order="image_first")
    assert bb.peft_model is not None


def test_reasoner_order_is_checked_against_the_engine(reasoner_dir):
    from edgevr.reasoner import resolve_reasoner

    bb = tiny_backbone("tiny-qwen2.5-vl")
    assert resolve_reasoner(str(reasoner_dir), bb, order="image_first").cfg.order == "image_first"
    assert resolve_reasoner(str(reasoner_dir), bb).cfg.order == "image_first"  # None: not checked
    with pytest.raises(EdgevrError, match="trained for order image_first, but the run uses prompt_first"):
        resolve_reasoner(str(reasoner_dir), bb, order="prompt_first")
    assert resolve_reasoner("random:1", bb, order="prompt_first").cfg.order == "prompt_first"


@pytest.mark.parametrize("spec", ["random:99999999999999999999999", "random:18446744073709551616", "random:-1",
                                  "random:1e3", "random:", "random:١"])
def test_bad_random_seeds(capsys, frame, spec):
    one_line_error(*cli(capsys, "run", "--reasoner", spec, "--image", str(frame), "--prompt", "Q?")[::2],
                   "expected random:SEED with an integer seed in [0, 2^64)")


def test_the_largest_seed_works(capsys, frame):
    code, _, err = cli(capsys, "run", "--reasoner", "random:18446744073709551615", "--image", str(frame),
                       "--prompt", "Q?", "--max-new-tokens", "1")
    assert code == 0, err


# --- images --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [(5000, 10), (10, 5000), (403, 2)])
def test_extreme_aspect_ratios(capsys, tmp_path, size, frame):
    p = tmp_path / "wide.png"
    Image.new("RGB", size, (9, 9, 9)).save(p)
    one_line_error(*cli(capsys, "run", "--image", str(p), "--prompt", "Q?")[::2], "extreme aspect ratio")


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_exif_orientation_is_applied_like_transformers(tmp_path, orientation):
    from transformers.image_utils import load_image as hf_load_image

    from edgevr.datasets import load_image

    img = Image.fromarray(np.random.RandomState(0).randint(0, 255, (40, 60, 3), dtype=np.uint8))
    exif = img.getexif()
    exif[0x0112] = orientation
    p = tmp_path / "rot.jpg"
    img.save(p, exif=exif, quality=95)
    ours, ref = load_image(p), hf_load_image(str(p))
    assert ours.size == ref.size == ((40, 60) if orientation in (6, 8) else (60, 40))
    assert np.array_equal(np.asarray(ours), np.asarray(ref))


# --- the CLI -------------------------------------------------------------------------------------------------------
def test_plain_text_answers_escape_control_bytes(capsys, monkeypatch, frame):
    from edgevr import runtime

    said = SimpleNamespace(answer="ok\x1b[31mred\x07\r\u202eevil\nline 2\tx")
    fake = SimpleNamespace(answer=lambda *a, **k: said, answer_request=lambda *a, **k: said)
    monkeypatch.setattr(runtime.Engine, "load", classmethod(lambda cls, *a, **k: fake))
    code, out, err = cli(capsys, "run", "--image", str(frame), "--prompt", "Q?")
    assert code == 0, err
    assert out == "ok\\x1b[31mred\\x07\\x0d\\u202eevil\nline 2\tx\n"
    assert printable("caf\u00e9 \U0001F916") == "caf\u00e9 \U0001F916"


def test_an_undecodable_prompt(capsys, frame):
    one_line_error(*cli(capsys, "run", "--image", str(frame), "--prompt", "\udcff\udcfe bad")[::2],
                   "--prompt is not valid UTF-8")


BASE_INSTALL = r"""
import contextlib, io, json, sys
for name in ("torch", "transformers", "safetensors", "matplotlib", "peft", "accelerate", "onnx", "onnxscript"):
    sys.modules[name] = None  # `import name` raises ModuleNotFoundError; importlib.util.find_spec(name) is None
from edgevr.cli import main
out = []
for argv in json.loads(sys.argv[1]):
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    out.append(dict(argv=argv, rc=rc, err=err.getvalue(), out=std.getvalue()))
print(json.dumps(out))
"""


def test_the_base_install_says_which_extra_a_command_needs(tmp_path, frame):
    """torch, transformers and matplotlib unimportable (tests/smoke_notorch.sh checks a real venv without them)."""
    cases = [
        (["--help"], 0, "usage: edgevr"),  # every command's module imports without torch: their help works too
        ([], 2, "usage:"),
        (["run", "--image", str(frame), "--prompt", "Q?", "--max-new-tokens", "3"], 0,
         "the onnx backend answers with the shipped mini-social int8 artifact"),
        (["run", "--backend", "torch", "--image", str(frame), "--prompt", "Q?"], 2, "`edgevr run` needs torch"),
        (["export", "--out", str(tmp_path / "a")], 2, "`edgevr export` needs torch"),
        (["train", "--out", str(tmp_path / "r")], 2, "`edgevr train` needs torch"),
        (["train", "--help"], 0, "usage: edgevr train"),  # help needs no extra (issue 24 item 8)
        (["export", "--help"], 0, "usage: edgevr export"),
        (["report", "--help"], 0, "usage: edgevr report"),
        (["merge", "a", "b", "--out", str(tmp_path / "m")], 2, "`edgevr merge` needs torch"),
        (["bench", "--backend", "onnx", "--plot", str(tmp_path / "p.png")], 2, "`edgevr bench --plot` needs"),
        (["report", "--runs", str(tmp_path), "--out", str(tmp_path / "rep")], 2, "`edgevr report` needs matplotlib"),
        (["eval", "--help"], 0, "usage:"),
    ]
    r = subprocess.run([sys.executable, "-c", BASE_INSTALL, json.dumps([c[0] for c in cases])], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    for (argv, rc, needle), got in zip(cases, json.loads(r.stdout.strip().splitlines()[-1])):
        text = got["err"] + got["out"]
        assert got["rc"] == rc and needle in text and "Traceback" not in text, got
        if rc == 2 and needle != "usage:":
            assert len(got["err"].strip().splitlines()) == 1 and "pip install 'edgevr[torch]'" in got["err"], got
    assert not any((tmp_path / n).exists() for n in ("a", "r", "p.png", "rep"))


def test_python_m_edgevr_bare_prints_usage():
    r = subprocess.run([sys.executable, "-m", "edgevr"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("usage: edgevr") and "Traceback" not in r.stderr


# --- numbers and output paths, checked before any work (issue 10) ------------------------------------------------
RUN = ["run", "--image", "{frame}", "--prompt", "Q?"]
EVAL = ["eval", "--task", "intentions", "--synthetic-n", "10", "--size", "32x24", "--out", "{tmp}/e"]
TRAIN = ["train", "--data", "synthetic", "--synth-n", "10", "--out", "{tmp}/t"]
ARG_ROWS = [
    ("run tokens 0", RUN + ["--max-new-tokens", "0"], "argument --max-new-tokens: must be an integer in [1,"),
    ("run tokens -1", RUN + ["--max-new-tokens", "-1"], "got -1"),
    ("run tokens past the context", RUN + ["--max-new-tokens", "5000"], "does not fit the model's context of 2048"),
    ("run tau 2", RUN + ["--tau", "2"], "argument --tau: must be a finite number in [0, 1], got 2.0"),
    ("run tau nan", RUN + ["--tau", "nan"], "argument --tau: must be a finite number in [0, 1], got nan"),
    ("run tau -inf", RUN + ["--tau=-inf"], "got -inf"),
    ("run huge seed", RUN + ["--seed", str(2 ** 64)], "argument --seed: must be an integer in [0, 4294967295]"),
    ("run seed text", RUN + ["--seed", "1e3"], "argument --seed: must be an integer in [0, 4294967295], got '1e3'"),
    ("run missing flag", ["run", "--image", "{frame}"], "the following arguments are required: --prompt"),
    # issue 24 item 3: the prompt, its images (twice in the loop) and the answer must fit the context together
    ("run loop past the context", RUN + ["--max-new-tokens", "2040"], "the request does not fit the model's context"),
    ("run baseline past the context", RUN + ["--mode", "baseline", "--max-new-tokens", "2040"],
     "the prompt is"),
    ("run naive past the context", RUN + ["--mode", "naive", "--max-new-tokens", "2040"], "does not fit the model's"),
    ("run onnx without artifact", RUN + ["--backend", "onnx", "--model", "tiny-qwen2.5-vl"],
     "--backend onnx needs --artifact DIR"),
    ("bench onnx without artifact", ["bench", "--backend", "onnx"], "--backend onnx needs --artifact DIR"),
    ("train batch 0", TRAIN + ["--batch-size", "0"], "argument --batch-size: must be an integer in [1, 65536]"),
    ("train accum 0", TRAIN + ["--grad-accum", "0"], "argument --grad-accum: must be an integer in [1, 65536]"),
    ("train lr -1", TRAIN + ["--lr", "-1"], "argument --lr: must be a finite number > 0, got -1.0"),
    ("train lr nan", TRAIN + ["--lr", "nan"], "argument --lr: must be a finite number > 0, got nan"),
    ("train lr inf", TRAIN + ["--lr", "inf"], "got inf"),
    ("train steps -1", TRAIN + ["--steps", "-1"], "argument --steps: must be an integer >= 0"),
    ("train dropout 1", TRAIN + ["--reasoner-dropout", "1"], "argument --reasoner-dropout: must be a finite number"),
    ("train stage 3", TRAIN + ["--stage", "3"], "argument --stage: invalid choice: 3"),
    ("train max bad 0", TRAIN + ["--max-bad-steps", "0"], "argument --max-bad-steps: must be an integer"),
    ("train huge seed", TRAIN + ["--seed", "99999999999999999999"], "argument --seed: must be an integer in [0,"),
    ("train synth size", TRAIN + ["--synth-size", "0x0"], "expected WIDTHxHEIGHT with sides in [1, 8192]"),
    ("train out a file", ["train", "--out", "{frame}"], "argument --out: {frame}: is a file, not a directory"),
    ("train out under a file", ["train", "--out", "{frame}/r"], "{frame} is a file, not a directory"),
    ("train config lr", ["train", "--config", "{tmp}/c.json", "--out", "{tmp}/t"], "--lr must be a finite number > 0"),
    ("sweep n-lrs 0", ["sweep", "--n-lrs", "0", "--out", "{tmp}/s"], "argument --n-lrs: must be an integer in [1,"),
    ("sweep lr-min 0", ["sweep", "--lr-min", "0", "--out", "{tmp}/s"], "argument --lr-min: must be a finite number > 0"),
    ("sweep lr-min > lr-max", ["sweep", "--lr-min", "1", "--lr-max", "0.1", "--out", "{tmp}/s"],
     "--lr-min 1.0 is above --lr-max 0.1"),
    ("sweep alpha", ["sweep", "--alpha", "1.5", "--out", "{tmp}/s"], "argument --alpha: must be a finite number in"),
    ("merge alpha", ["merge", "a", "b", "--alpha", "nan", "--out", "{tmp}/m"], "argument --alpha: must be a finite"),
    ("eval json a dir", EVAL + ["--json", "{tmp}"], "argument --json: {tmp}: is a directory, not a file"),
    ("eval json missing folder", EVAL + ["--json", "{tmp}/no/s.json"], "its folder {tmp}/no does not exist"),
    ("eval out a file", EVAL + ["--out", "{frame}"], "argument --out: {frame}: is a file, not a directory"),
    ("eval size 0x0", EVAL + ["--size", "0x0"], "argument --size: expected WIDTHxHEIGHT with sides in [1, 8192]"),
    ("eval tau nan", EVAL + ["--tau", "nan"], "argument --tau: must be a finite number in [0, 1], got nan"),
    ("eval tokens 0", EVAL + ["--max-new-tokens", "0"], "argument --max-new-tokens: must be an integer in [1,"),
    # (checked once the model is loaded: the synthetic data and config.json are written by then)
    ("eval tokens past the context", EVAL + ["--max-new-tokens", "4096"], "does not fit the model's context"),
    ("eval limit 0", EVAL + ["--limit", "0"], "argument --limit: must be an integer >= 1, got 0"),
    ("eval episodes 0", ["eval", "--task", "navigation", "--episodes", "0"], "argument --episodes: must be an"),
    ("eval huge data seed", EVAL + ["--data-seed", str(2 ** 40)], "argument --data-seed: must be an integer in [0,"),
    ("ablate out a file", ["ablate", "--task", "intentions", "--out", "{frame}"], "{frame}: is a file, not a"),
    ("bench reps 0", ["bench", "--reps", "0"], "argument --reps: must be an integer >= 1, got 0"),
    ("bench reps text", ["bench", "--reps", "many"], "argument --reps: must be an integer >= 1, got 'many'"),
    ("bench json missing folder", ["bench", "--json", "{tmp}/no/b.json"], "its folder {tmp}/no does not exist"),
    ("bench plot a dir", ["bench", "--plot", "{tmp}"], "argument --plot: {tmp}: is a directory, not a file"),
    ("bench batch 0", ["bench", "--batch-size", "0"], "argument --batch-size: must be an integer in [1, 1024]"),
    ("bench images 0", ["bench", "--images", "0"], "argument --images: must be an integer in [1, 64]"),
    ("bench size", ["bench", "--image-size", "0x10"], "argument --image-size: expected WIDTHxHEIGHT"),
    ("bench max-seconds", ["bench", "--max-seconds", "0"], "argument --max-seconds: must be a finite number > 0"),
    ("bench tau", ["bench", "--tau", "nan"], "argument --tau: must be a finite number in [0, 1]"),
    ("bench threads", ["bench", "--threads", "-2"], "argument --threads: must be an integer in [0, 4096]"),
    ("export fixture tokens 0", ["export", "--out", "{tmp}/a", "--fixture-tokens", "0"],
     "argument --fixture-tokens: must be an integer in [1, 4096], got 0"),
    ("export opset 5", ["export", "--out", "{tmp}/a", "--opset", "5"], "argument --opset: must be an integer in [14, 20]"),
    ("export opset 99", ["export", "--out", "{tmp}/a", "--opset", "99"], "got 99"),
    ("export agreement", ["export", "--out", "{tmp}/a", "--min-agreement", "1.5"], "argument --min-agreement: must be"),
    ("export out a file", ["export", "--out", "{frame}"], "argument --out: {frame}: is a file, not a directory"),
    ("serve port", ["serve", "--port", "70000"], "argument --port: must be an integer in [0, 65535], got 70000"),
    ("serve batch 0", ["serve", "--max-batch", "0"], "argument --max-batch: must be an integer in [1, 1024]"),
    ("serve timeout", ["serve", "--request-timeout", "-1"], "argument --request-timeout: must be a finite number >= 0"),
    ("serve cache nan", ["serve", "--cache-mb", "nan"], "argument --cache-mb: must be a finite number >= 0, got nan"),
    ("synth n 0", ["data", "synth", "--out", "{tmp}/d", "--n", "0"], "argument --n: must be an integer >= 1, got 0"),
    ("synth size 0x0", ["data", "synth", "--out", "{tmp}/d", "--size", "0x0"], "expected WIDTHxHEIGHT with sides"),
    ("synth huge seed", ["data", "synth", "--out", "{tmp}/d", "--seed", str(2 ** 33)], "argument --seed: must be"),
    ("report out a file", ["report", "--out", "{frame}"], "argument --out: {frame}: is a file, not a directory"),
]


@pytest.mark.parametrize("argv, message", [r[1:] for r in ARG_ROWS], ids=[r[0] for r in ARG_ROWS])
def test_bad_numbers_and_output_paths_are_one_line_before_any_work(capsys, tmp_path, frame, argv, message):
    (tmp_path / "c.json").write_text(json.dumps({"lr": -1}))
    fill = (lambda s: s.format(frame=frame, tmp=tmp_path))
    before = tree_state(tmp_path)
    one_line_error(*cli(capsys, *map(fill, argv))[::2], fill(message))
    assert tree_state(tmp_path) == before or "model's context" in message


# --- several images per prompt (issue 12) --------------------------------------------------------------------------
def test_frames_multi_on_a_row_with_one_frame_is_one_line(tmp_path, capsys, frame):
    data = tmp_path / "m.jsonl"
    data.write_text(json.dumps({"images": [str(frame), str(frame)], "description": "x"}) + "\n"
                    + json.dumps({"images": [str(frame)], "description": "y"}) + "\n")
    code, _, err = cli(capsys, "eval", "--task", "mementos", "--data", str(data), "--frames", "multi",
                       "--max-new-tokens", "2", "--out", str(tmp_path / "r"))
    one_line_error(code, err, f"{data}:2: --frames multi needs a sequence, this row has one frame")
    code, out, err = cli(capsys, "eval", "--task", "mementos", "--data", str(data), "--frames", "multi",
                         "--max-new-tokens", "2", "--skip-bad", "--out", str(tmp_path / "s"))
    assert code == 0 and "n=1" in out and "skipped=1" in out, err  # --skip-bad counts it instead


def test_more_images_than_two_passes_can_hold_is_one_line(tmp_path, capsys):
    big = tmp_path / "big.png"
    random_image(1, (640, 480)).save(big)  # 48 tokens on tiny-qwen2.5-vl: 45 images need > 4096 for two passes
    code, _, err = cli(capsys, "run", "--model", "tiny-qwen2.5-vl", "--prompt", "Q?", *["--image", str(big)] * 45)
    one_line_error(code, err, "the prompt is too long")
    assert "with 45 images, the model's context is 4096" in err


@pytest.mark.parametrize("k", ["0", "-1", "100000"])
def test_navigation_history_that_cannot_run_is_one_line(tmp_path, capsys, k):
    code, _, err = cli(capsys, "eval", "--task", "navigation", "--episodes", "1", "--max-steps", "1", "--size",
                       "32x24", "--history", k, "--out", str(tmp_path / "r"))
    one_line_error(code, err, "--history")
    assert ("must be an integer in [1," if int(k) < 1 else "the prompt is too long") in err


@pytest.mark.parametrize("name", ["tiny-qwen2.5-vl", "tiny-gemma3", "tiny-llava-ov-1.5"])
def test_mixed_image_sizes_in_one_prompt_are_taken_by_every_backbone(tmp_path, capsys, name):
    """Documented behaviour, not a refusal: each image keeps its own grid (Qwen2.5-VL, OneVision-1.5) or is
    resized on its own (Gemma 3), so sizes and aspect ratios may differ within a prompt."""
    paths = [tmp_path / "wide.png", tmp_path / "tall.png"]
    random_image(2, (200, 40)).save(paths[0])
    random_image(3, (36, 150)).save(paths[1])
    code, out, err = cli(capsys, "run", "--model", name, "--prompt", "Q?", "--max-new-tokens", "2", "--json",
                         "--image", str(paths[0]), "--image", str(paths[1]))
    assert code == 0 and json.loads(out)["images"] == 2, err


@pytest.mark.parametrize("env, value, needle", [
    ("EDGEVR_SEED", "abc", "argument --seed: must be an integer in [0, 4294967295], got 'abc'"),
    ("EDGEVR_TAU", "nan", "argument --tau: must be a finite number in [0, 1], got nan"),
    ("EDGEVR_MAX_NEW_TOKENS", "0", "argument --max-new-tokens: must be an integer in [1,"),
    ("EDGEVR_CACHE_MB", "-1", "argument --cache-mb: must be a finite number >= 0"),
])
def test_dora_node_settings_from_the_environment_are_range_checked(monkeypatch, capsys, env, value, needle):
    monkeypatch.setenv(env, value)
    code, _, err = cli(capsys, "dora-node")
    one_line_error(code, err, needle)


def test_the_pixel_cap_is_a_flag(capsys, monkeypatch, frame):
    from edgevr import datasets

    monkeypatch.setattr(datasets, "MAX_PIXELS", datasets.MAX_PIXELS)  # restored after the test
    one_line_error(*cli(capsys, *RUN_ONNX(artifact("tiny-qwen2.5-vl"), frame), "--max-pixels", "1000")[::2],
                   "96x64 image has 0.0 MP, more than the 0.001 MP limit (--max-pixels raises it)")
    one_line_error(*cli(capsys, *RUN_ONNX(artifact("tiny-qwen2.5-vl"), frame), "--max-pixels", "0")[::2],
                   "argument --max-pixels: must be an integer in [1,")


def test_a_huge_image_is_refused_from_its_header(capsys, tmp_path):
    """An 8000x8000 PNG of a few hundred KB (64 MP, decoding it costs seconds and ~200 MB) is refused before any pixel
    is decoded, in every entry that takes image bytes."""
    from edgevr.session import decode_image_bytes

    path = tmp_path / "huge.png"
    Image.new("L", (8000, 8000)).save(path, optimize=False)
    one_line_error(*cli(capsys, "run", "--image", str(path), "--prompt", "Q?")[::2],
                   "8000x8000 image has 64.0 MP, more than the 40 MP limit (--max-pixels raises it)")
    with pytest.raises(EdgevrError, match="more than the 40 MP limit"):
        decode_image_bytes(path.read_bytes(), "image_url")


def test_serve_and_dora_defaults_a_robot_expects():
    from edgevr.cli import build_parser
    from edgevr.constants import DEFAULT_CACHE_MB

    serve = build_parser(["serve"]).parse_args(["serve", "--request-timeout", "0"])
    assert serve.request_timeout == 0 and serve.cache_mb == DEFAULT_CACHE_MB > 0  # 0 = no limit, as its help says
    assert build_parser(["dora-node"]).parse_args(["dora-node"]).cache_mb == DEFAULT_CACHE_MB
    assert build_parser(["serve"]).parse_args(["serve", "--cache-mb", "0"]).cache_mb == 0


def test_export_refuses_a_lora_reasoner_in_one_line(capsys, tmp_path, reasoner_dir):
    """The deploy runtime has one decoder for both passes, so a stage-2 reasoner's pass-1-only LoRA cannot be
    exported faithfully: refused before anything is written."""
    d = tmp_path / "r"
    shutil.copytree(reasoner_dir, d)
    shutil.copytree(reasoner_dir.parent / "lora", d / "lora")
    one_line_error(*cli(capsys, "export", "--model", "tiny-qwen2.5-vl", "--reasoner", str(d), "--out",
                        str(tmp_path / "art"))[::2], "the reasoner comes with a LoRA adapter")
    assert not (tmp_path / "art").exists()
