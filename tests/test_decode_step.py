"""decoder_step.onnx (issue 30): the decode step on GroupQueryAttention over KV buffers written in place gives the
old path's (decoder.onnx, concatenated KV) greedy tokens and logits, on every tiny backbone and the quantised
exports; forks of its cache are independent; artifacts without it keep the old path. Both graphs read the weights
they share (quantised too) from one file, decoder.onnx.data, checked by the manifest like every other file; a step
graph that holds its own weights (exported before) still loads."""

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from conftest import TINY, random_image
from export_fixtures import artifact

from edgevr.deploy import DeployEngine
from edgevr.deploy.artifact import seal
from edgevr.deploy.step import KvBuffers
from edgevr.driver import Seq
from edgevr.engine import EngineSpec, open_engine
from edgevr.errors import EdgevrError
from edgevr.export import ExportConfig, export_artifact

PROMPT = "What is in front of the robot?"


def engines(art, **kw):
    """(the engine on the step graph, the same artifact with every step on decoder.onnx); neither on the native
    kernel an fp32 artifact decodes on by default (tests/test_deploy_native.py)."""
    new = open_engine(EngineSpec(backend="onnx", artifact=str(art), threads=1, keep_logits=True, **kw))
    old = open_engine(EngineSpec(backend="onnx", artifact=str(art), threads=1, keep_logits=True, **kw))
    new.backend.drop_native()
    old.backend.drop_native()
    assert new.backend.step_graph is not None, "the artifact has no step graph"
    old.backend.step_graph = None
    return new, old


def step_graph_backend(art):
    be = DeployEngine(art, threads=1).backend
    be.drop_native()
    return be


def decoder_backend(art):
    be = step_graph_backend(art)
    be.step_graph = None
    return be


def counted(be):
    """Counts the step graph's runs (the test must see the new path taken)."""
    calls, step = [], be.step_graph.step
    be.step_graph.step = lambda *a: calls.append(1) or step(*a)
    return calls


def same_answers(new, old, img, prompt=PROMPT, mode="loop", tol=1e-4):
    a = new.answer(img, prompt, mode=mode, max_new_tokens=10)
    b = old.answer(img, prompt, mode=mode, max_new_tokens=10)
    assert a.tokens == b.tokens
    assert len(a.logits) == len(b.logits) >= 2
    assert max(float(np.abs(x - y).max()) for x, y in zip(a.logits, b.logits)) <= tol
    return a


@pytest.mark.parametrize("name", TINY)
def test_the_step_graph_gives_the_old_paths_tokens_and_logits(name):
    art = artifact(name)
    step = json.loads((art / "manifest.json").read_text())["decode_step"]
    assert step["file"] == "decoder_step.onnx" and step["kv"] == "in_place"
    new, old = engines(art)
    calls = counted(new.backend)
    for mode in ("loop", "baseline"):
        for seed, size in ((0, (120, 90)), (3, (90, 140))):
            same_answers(new, old, random_image(seed, size), mode=mode)
    assert len(calls) >= 4


def test_the_step_graph_is_one_gqa_node_per_layer_with_t_fixed_to_one():
    g = onnx.load(str(artifact("tiny-qwen2.5-vl") / "decoder_step.onnx"), load_external_data=False).graph
    n_layers = sum(i.name.startswith("past_key_") for i in g.input)
    assert sum(n.op_type == "GroupQueryAttention" for n in g.node) == n_layers
    assert not any(n.op_type == "Concat" and any("past_" in i for i in n.input) for n in g.node)
    x = next(i for i in g.input if i.name == "inputs_embeds").type.tensor_type.shape.dim
    assert [d.dim_value for d in x[:2]] == [1, 1]


def _prefilled(be, n_ids=12, seed=0):
    """A text-only prefix of n_ids tokens, prefilled on decoder.onnx: (its Seq, its dict cache)."""
    ids = np.random.default_rng(seed).integers(3, 200, (1, n_ids))
    mask = np.ones_like(ids)
    pos = np.arange(n_ids)[None]
    if be.attn.mrope:
        pos = np.broadcast_to(pos, (3, 1, n_ids)).copy()
    seq = Seq(ids, mask, pos, n_ids)
    _, _, cache = be.prefill(seq, 0, n_ids, None, be.new_cache())
    return seq, cache


def _grow(seq, token):
    pos = seq.positions[..., -1:] + 1
    return Seq(np.concatenate([seq.ids, [[token]]], 1), np.concatenate([seq.mask, [[1]]], 1),
               np.concatenate([seq.positions, pos], -1), seq.L1)


def _decode(be, seq, cache, tokens):
    out = []
    for t in tokens:
        seq = _grow(seq, t)
        logits, cache = be.step(seq, [t], cache)
        out.append(logits)
    return out, cache


@pytest.mark.parametrize("name", TINY)
def test_the_kv_buffers_are_written_in_place(name):
    be = step_graph_backend(artifact(name))
    seq, cache = _prefilled(be)
    before = {k: v.copy() for k, v in cache.items()}
    n = seq.ids.shape[1]
    logits, kv = be.step(_grow(seq, 5), [5], cache)
    assert isinstance(kv, KvBuffers) and kv.n == n + 1
    ptrs = {k: (id(v), v.ctypes.data) for k, v in kv.bufs.items()}
    _, kv2 = _decode(be, _grow(seq, 5), kv, [7, 9])
    assert kv2 is kv and kv.n == n + 3
    assert {k: (id(v), v.ctypes.data) for k, v in kv.bufs.items()} == ptrs  # no new buffers, no copies
    for k, v in cache.items():  # the prefill's cache (a frame-cache entry may hold it) is untouched
        np.testing.assert_array_equal(v, before[k])
    # the columns written are the old path's present KV
    be_old = decoder_backend(artifact(name))
    _, ref = _decode(be_old, seq, cache, [5, 7, 9])
    for k, v in ref.items():
        assert v.shape[2] == n + 3
        np.testing.assert_allclose(kv.bufs[k][:, :, :n + 3], v, atol=1e-5)


def test_the_buffers_grow_past_their_capacity():
    be = step_graph_backend(artifact("tiny-qwen2.5-vl"))
    old = decoder_backend(artifact("tiny-qwen2.5-vl"))
    seq, cache = _prefilled(be)
    kv = KvBuffers.of(cache, seq.ids.shape[1] + 2)  # room for two steps, then it doubles
    tokens = [5, 6, 7, 8, 9]
    got, kv = _decode(be, seq, kv, tokens)
    want, _ = _decode(old, seq, cache, tokens)
    assert kv.capacity > seq.ids.shape[1] + 2
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-4)


@pytest.mark.parametrize("name", TINY)
def test_forked_caches_decode_independently(name):
    be = step_graph_backend(artifact(name))
    old = decoder_backend(artifact(name))
    seq, cache = _prefilled(be)
    _, kv = _decode(be, seq, cache, [5])
    fork = be.fork(kv)
    assert fork is not kv and all(fork.bufs[k] is not v for k, v in kv.bufs.items())
    s1 = _grow(seq, 5)
    a, _ = _decode(be, s1, kv, [11, 12, 13])  # the two forks continue with different tokens
    b, _ = _decode(be, s1, fork, [21, 22])
    c, _ = _decode(be, s1, be.crop(fork, s1.ids.shape[1]), [31])  # a crop of a step cache is the old dict
    for got, toks in ((a, [5, 11, 12, 13]), (b, [5, 21, 22]), (c, [5, 31])):
        want, _ = _decode(old, seq, cache, toks)
        for g, w in zip(got, want[1:]):
            np.testing.assert_allclose(g, w, atol=1e-4)


def test_the_frame_cache_and_prefix_reuse_stay_exact():
    """The driver's frame cache keeps pass 1's prefix cache and forks it per request: decoding on the step graph
    must not write into it."""
    new, old = engines(artifact("tiny-qwen2.5-vl"), cache_mb=64)
    img = random_image(4, (120, 90))
    for prompt in (PROMPT, "Is it safe to walk to the left?", PROMPT):
        for mode in ("loop", "baseline"):
            same_answers(new, old, img, prompt, mode)


@pytest.mark.parametrize("quant", ["int8", "int4"])
def test_quantised_artifacts_get_a_quantised_step_graph(quant):
    art = artifact("tiny-qwen2.5-vl", quant)
    g = onnx.load(str(art / "decoder_step.onnx"), load_external_data=False).graph
    ops = {n.op_type for n in g.node}
    assert "GroupQueryAttention" in ops and ops & {"MatMulNBits", "DynamicQuantizeMatMul", "MatMulInteger"}
    dec = {t.name for t in onnx.load(str(art / "decoder.onnx"), load_external_data=False).graph.initializer}
    big = [t.name for t in g.initializer if np.prod(t.dims) > 256]
    assert big and set(big) <= dec  # the same exported (and quantised) weights, by name
    new, old = engines(art)
    same_answers(new, old, random_image(0, (120, 90)))


def test_an_artifact_without_a_step_graph_keeps_the_old_path(tmp_path, monkeypatch):
    """Where the step graph does not reproduce decoder.onnx, the export drops it and says why; the runtime then
    runs every step on decoder.onnx (as for artifacts exported before it)."""
    import edgevr.export.step as step

    monkeypatch.setattr(step, "step_error", lambda bb, root: 1.0)
    out = tmp_path / "art"
    m = export_artifact(ExportConfig(model="tiny-qwen2.5-vl", out=str(out), fixture_tokens=4), progress=False)
    assert m["decode_step"]["file"] is None and "differs" in m["decode_step"]["reason"]
    assert not list(out.glob("decoder_step.onnx*"))
    eng = DeployEngine(out, threads=1, keep_logits=True)
    assert eng.backend.step_graph is None
    assert m["validation"]["passed"]
    assert eng.answer(random_image(0, (120, 90)), PROMPT, max_new_tokens=4).tokens


def test_export_no_decode_step_writes_the_old_artifact(tmp_path):
    """`edgevr export --no-decode-step`: no decoder_step.onnx (the decoder's weights once in RAM), said in the
    manifest; the runtime decodes on decoder.onnx."""
    from edgevr.cli import main

    out = tmp_path / "art"
    assert main(["export", "--model", "tiny-qwen2.5-vl", "--out", str(out), "--no-decode-step",
                 "--fixture-tokens", "2"]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["decode_step"] == {"file": None, "reason": "not asked for (ExportConfig.decode_step=False)"}
    assert not list(out.glob("decoder_step.onnx*")) and DeployEngine(out, threads=1).backend.step_graph is None


def _initializers(path):
    """{name: (where its bytes are: None inside the graph, else (file, offset, length)), bytes}."""
    out = {}
    for t in onnx.load(str(path), load_external_data=False).graph.initializer:
        ext = {e.key: e.value for e in t.external_data}
        where = (ext["location"], int(ext["offset"]), int(ext["length"])) if ext else None
        out[t.name] = where, where[2] if where else len(t.raw_data)
    return out


@pytest.mark.parametrize("quant", ["none", "int8", "int4"])
def test_the_two_graphs_store_each_shared_weight_once(quant):
    """Every initializer of the step graph of 64 bytes or more (quantised: the weights, their scales and zero
    points) is one of decoder.onnx's, read from the same bytes of decoder.onnx.data; the step graph holds none."""
    art = artifact("tiny-qwen2.5-vl", quant)
    dec, step = _initializers(art / "decoder.onnx"), _initializers(art / "decoder_step.onnx")
    big = {k: where for k, (where, n) in step.items() if n >= 64}
    assert big and all(w is not None and w[0] == "decoder.onnx.data" for w in big.values())
    assert set(big.values()) <= {w for w, _ in dec.values()}
    assert not list(art.glob("decoder_step.onnx.data"))
    shared = sum(w[2] for w in big.values())
    inside = sum(n for w, n in step.values() if w is None)
    assert inside < 0.01 * shared  # the rest of decoder_step.onnx is the graph
    data = (art / "decoder.onnx.data").stat().st_size  # decoder.onnx's weights once, page-aligned
    assert shared <= data <= sum(n for w, n in dec.values() if w) + 4096 * len(dec)
    m = json.loads((art / "manifest.json").read_text())
    assert m["decode_step"]["weights"] == "decoder.onnx.data" and m["decode_step"]["own_bytes"] == inside
    assert m["decode_step"]["shared_bytes"] == shared
    assert "decoder.onnx.data" in m["sha256"]


def _flip_a_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("breakage, message", [(_flip_a_byte, "does not match its sha256"),
                                               (Path.unlink, "is missing")], ids=["modified", "missing"])
def test_a_tampered_shared_weight_file_is_refused(tmp_path, breakage, message):
    art = tmp_path / "art"
    shutil.copytree(artifact("tiny-qwen2.5-vl"), art)
    breakage(art / "decoder.onnx.data")
    with pytest.raises(EdgevrError) as e:
        DeployEngine(art, threads=1)
    assert f"decoder.onnx.data {message}" in str(e.value) and "\n" not in str(e.value)


def test_an_artifact_whose_graphs_hold_their_own_weights_still_loads(tmp_path):
    """As exported before decoder.onnx.data: each graph's weights inside it (the step graph's a copy)."""
    art = tmp_path / "art"
    shutil.copytree(artifact("tiny-qwen2.5-vl"), art)
    for graph in ("decoder.onnx", "decoder_step.onnx"):
        onnx.save_model(onnx.load(str(art / graph)), str(art / graph))  # loaded with its data: saved inside
    (art / "decoder.onnx.data").unlink()
    m = json.loads((art / "manifest.json").read_text())
    for key in ("weights", "shared_bytes", "own_bytes"):
        del m["decode_step"][key]
    del m["native_decode"]  # exported before that too
    seal(art, m)  # the files' sha256 again
    assert all(w is None for w, _ in _initializers(art / "decoder_step.onnx").values())
    new, old = engines(art)
    same_answers(new, old, random_image(0, (120, 90)))
