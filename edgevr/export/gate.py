"""The validation gate: the artifact (the onnx backend) against the torch backend, through the same driver."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from edgevr.export.config import FIXTURES, ExportConfig, model_gate

ANSWERS_KEPT = 0.95  # a quantised artifact "keeps the answers" when >= this share of test answers equal fp32's
AGREEMENT_MARGIN = 0.05  # the floor sits this far below the lowest fixture agreement of an artifact that keeps them
REL_MARGIN = 1.25


def fixture_image(size, seed: int):
    from PIL import Image

    rng = np.random.RandomState(seed)
    return Image.fromarray(rng.randint(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def _worst(*xs: float) -> float:
    """max that keeps NaN (Python's max drops it depending on argument order)."""
    return float(np.max(np.asarray(xs, dtype=np.float64)))


def fixture_cases(model: str) -> list:
    """(image, prompt) pairs the gate runs: the model's own scene fixtures (gate.json), else the noise FIXTURES."""
    spec = model_gate(model).get("fixtures")
    if not spec:
        return [(fixture_image(size, seed=i), prompt) for i, (size, prompt) in enumerate(FIXTURES)]
    from edgevr.synth import format_mcq, make_sample

    cases = []
    for i in range(int(spec["n"])):
        s = make_sample(i, int(spec["synth_seed"]), tuple(spec["size"]), hard=i % 2 == 1)
        cases.append((s.image, format_mcq(s.question, s.options)))
    return cases


def calibrated_floor(rows: dict) -> dict:
    """Token-agreement floors per quantisation from measured variants (rows: variant -> {quant, gate:
    {token_agreement}, answer_agreement_with_fp32}): AGREEMENT_MARGIN below the lowest fixture agreement among the
    variants that keep the test answers, or, where none does, just above the best measured (so all are refused).
    `separates` says whether every variant that changes answers falls below the floor. Where a variant that keeps
    the answers has logits further from fp32's than the quantisation's default ceiling (GATES max_rel_dlogits),
    the ceiling moves to REL_MARGIN x the largest such distance: the answers, not the logits, are what is kept."""
    from edgevr.export.config import GATES

    out = {}
    for q in ("int8", "int4"):
        mine = [r for r in rows.values() if r["quant"] == q]
        if not mine:
            continue
        good = [r["gate"]["token_agreement"] for r in mine if r["answer_agreement_with_fp32"] >= ANSWERS_KEPT]
        bad = [r["gate"]["token_agreement"] for r in mine if r["answer_agreement_with_fp32"] < ANSWERS_KEPT]
        floor = min(good) - AGREEMENT_MARGIN if good else min(1.0, max(bad) + 1e-3)
        out[q] = {"min_agreement": round(max(0.0, floor), 4), "separates": all(b < floor for b in bad)}
        rel = [r["gate"]["max_rel_dlogits"] for r in mine
               if r["answer_agreement_with_fp32"] >= ANSWERS_KEPT and r["gate"].get("max_rel_dlogits") is not None]
        if rel and max(rel) > GATES[q]["max_rel_dlogits"]:
            out[q]["max_rel_dlogits"] = round(REL_MARGIN * max(rel), 4)
    return out


def validate(bb, reasoner, root: Path, cfg: ExportConfig, fixtures=None) -> dict:
    """The artifact vs the torch loop (Engine, mode loop, keep_logits) on fixture images: the artifact decodes
    teacher-forced on torch's greedy tokens, so every step compares logits after the same prefix: max |dlogits|,
    max relative L2, top-1 agreement per step; exact_tokens compares the free-running greedy tokens; image
    embeddings (original, and re-encoded with torch's own z) by relative L2."""
    from edgevr.driver import layout
    from edgevr.engine import EngineSpec, open_engine

    fixtures = fixture_cases(cfg.model) if fixtures is None else fixtures
    same = dict(order=cfg.order, ablation=cfg.ablation, pass2_layout=cfg.pass2_layout, keep_logits=True)
    eng = open_engine(EngineSpec(reasoner=None, **same), bb=bb, reasoner=reasoner)
    dep = open_engine(EngineSpec(backend="onnx", artifact=str(root), device="cpu", check_hashes=False, **same))
    rep = dict(fixtures=len(fixtures), tokens=cfg.fixture_tokens, max_dlogits=0.0, max_rel_dlogits=0.0,
               token_agreement=0.0, exact_tokens=True, image_embeds_rel=0.0, reencoded_rel=0.0, cases=[])
    for img, prompt in fixtures:
        size = img.size
        ref = eng.answer(img, prompt, mode="loop", max_new_tokens=cfg.fixture_tokens)
        free = dep.answer(img, prompt, mode="loop", max_new_tokens=cfg.fixture_tokens)
        got = dep.answer(img, prompt, mode="loop", force_tokens=ref.tokens)  # teacher-forced on torch's tokens
        dl = [float(np.abs(g - r.numpy()).max()) for g, r in zip(got.logits, ref.logits)]
        rl = [_rel(g, r.numpy()) for g, r in zip(got.logits, ref.logits)]
        agree = float(np.mean([a == b for a, b in zip(got.tokens, ref.tokens)]))
        # image embeddings: the original, and re-encoded with the torch loop's own z (the same steps the driver runs)
        tb, ob = eng.backend, dep.backend
        im, px = tb.preprocess(img), ob.preprocess(img)
        with torch.no_grad():
            h_ref = tb.encode([im])
            e_rel = _rel(ob.encode([px])[0], h_ref[0].numpy())
            r_rel = 0.0
            if reasoner is not None:
                seq, _ = layout(tb, [[im]], [eng.plan([im], prompt, mode="baseline")], pass2=False)
                hidden, _, _ = tb.prefill(seq, 0, seq.L1, tb.cat(h_ref), None)
                z = eng.driver._z(hidden, seq, 0, 0, 1)[0]
                r_rel = _rel(ob.reencode(px, z.numpy()), tb.reencode(im, z).numpy())
        rep["cases"].append(dict(size=list(size), torch_tokens=ref.tokens, onnx_tokens=free.tokens,
                                 max_dlogits=_worst(*dl), max_rel_dlogits=_worst(*rl), agreement=agree,
                                 image_embeds_rel=e_rel, reencoded_rel=r_rel))
        rep["max_dlogits"] = _worst(rep["max_dlogits"], *dl)
        rep["max_rel_dlogits"] = _worst(rep["max_rel_dlogits"], *rl)
        rep["token_agreement"] += agree / len(fixtures)
        rep["exact_tokens"] &= ref.tokens == free.tokens
        rep["image_embeds_rel"] = _worst(rep["image_embeds_rel"], e_rel)
        rep["reencoded_rel"] = _worst(rep["reencoded_rel"], r_rel)
    return rep


def check_gate(rep: dict, gate: dict, quant: str) -> list[str]:
    bad = []
    measured = ("max_dlogits", "max_rel_dlogits", "token_agreement", "image_embeds_rel", "reencoded_rel")
    nonfinite = [k for k in measured if not math.isfinite(rep[k])]
    nonfinite += [f"case {i} {k}" for i, c in enumerate(rep["cases"]) for k in c
                  if isinstance(c[k], float) and not math.isfinite(c[k])]
    if nonfinite:
        bad.append(f"non-finite {', '.join(nonfinite)} (NaN/inf weights or activations)")
    if quant == "none" and not rep["exact_tokens"]:
        bad.append("greedy tokens differ from the torch loop")
    if rep["max_dlogits"] > gate["max_dlogits"]:
        bad.append(f"max |dlogits| {rep['max_dlogits']:.3g} > {gate['max_dlogits']:.3g}")
    if rep["max_rel_dlogits"] > gate["max_rel_dlogits"]:
        bad.append(f"relative dlogits {rep['max_rel_dlogits']:.3g} > {gate['max_rel_dlogits']:.3g}")
    if rep["token_agreement"] < gate["min_agreement"]:
        bad.append(f"token agreement {rep['token_agreement']:.3f} < {gate['min_agreement']:.3f}")
    worst = max(rep["image_embeds_rel"], rep["reencoded_rel"])
    if worst > gate["max_image_rel"]:
        bad.append(f"image-embedding relative error {worst:.3g} > {gate['max_image_rel']:.3g}")
    return bad
