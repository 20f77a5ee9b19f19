"""The artifact directory: manifest.json + the files it lists, each with its sha256, and manifest.sha256, the
sha256 of the manifest itself (over its canonical JSON), so no byte of what the runtime reads is unchecked.

An artifact is refused (one-line EdgevrError) when: the manifest is not valid JSON or not an edgevr manifest, its
version is unknown, a field has the wrong type or is out of range (the schema below), a file path leaves the
artifact (absolute, `..`, a symlink out), the manifest's digest does not match manifest.sha256, a file is missing,
modified or unlisted, or the export's validation gate did not pass. `seal` is the one writer of manifest.json and
manifest.sha256 (the exporter calls it last).

This is an integrity check (corruption, partial copies, hand edits), not a signature: whoever can rewrite the files
can rewrite the digests too.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path, PurePosixPath

from edgevr.errors import EdgevrError
from edgevr.constants import DEFAULT_MODEL
from edgevr.deploy.preprocess import PROCESSORS
from edgevr.sequence import ABLATIONS, ORDERS, PASS2_LAYOUTS

FORMAT = "edgevr-artifact"
MANIFEST_VERSION = 1
REQUIRED_FILES = ("vision", "decoder", "embed", "tokenizer", "chat_template")
OPTIONAL_FILES = ("preprocessor", "reasoner")
MANIFEST, DIGEST = "manifest.json", "manifest.sha256"
MAX_DIM = 1 << 24  # no width, vocab or layer count is anywhere near this; bounds the allocations a manifest asks for


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def hash_files(root: Path) -> dict[str, str]:
    """sha256 of every file under root except the manifest and its digest, by relative path."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): sha256(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).as_posix() not in (MANIFEST, DIGEST)}


def list_files(root: Path) -> list[str]:
    """Relative paths of every file (or symlink) under root except the manifest and its digest; nothing is read."""
    root = Path(root)
    out = []
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if (p.is_symlink() or p.is_file()) and rel not in (MANIFEST, DIGEST):
            out.append(rel)
    return out


def _nonfinite_path(value, path: str = "") -> str | None:
    if isinstance(value, float) and not math.isfinite(value):
        return path or "(root)"
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for k, v in items:
        found = _nonfinite_path(v, f"{path}.{k}" if isinstance(k, str) else f"{path}[{k}]")
        if found:
            return found.lstrip(".")
    return None


def canonical(m: dict) -> bytes:
    """The bytes the manifest digest is taken over: sorted keys, no whitespace, ASCII, no NaN/Infinity."""
    try:
        return json.dumps(m, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()
    except ValueError:  # NaN/Infinity
        raise EdgevrError(f"the manifest cannot be written: {_nonfinite_path(m)} is not a finite number "
                          f"(store non-finite measurements as null)") from None


def manifest_digest(m: dict) -> str:
    return hashlib.sha256(canonical(m)).hexdigest()


def _write_atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def seal(root: str | Path, manifest: dict) -> dict:
    """Finish an artifact: set manifest["sha256"] to the hashes of every file under root, check the manifest
    against the schema (paths included), and write manifest.json and manifest.sha256, each atomically
    (temp file + rename; manifest.json first, so a crash in between leaves an artifact that is refused, never one
    that loads unchecked). Returns the manifest. Call it last, after the validation report is in the manifest."""
    root = Path(root)
    m = dict(manifest)
    m["sha256"] = hash_files(root)
    validate_manifest(m, root, require_passed=False)
    data = canonical(m)  # refuses NaN before anything is written
    _write_atomic(root / MANIFEST, (json.dumps(m, indent=2, allow_nan=False) + "\n").encode())
    _write_atomic(root / DIGEST, (hashlib.sha256(data).hexdigest() + "\n").encode())
    return m


# --- the schema --------------------------------------------------------------------------------------------------
class _Schema:
    """Field checks with one-line messages naming the field (e.g. `backbone.eos_ids[0]`)."""

    def __init__(self, root):
        self.root = root

    def fail(self, field: str, problem: str):
        raise EdgevrError(f"artifact {self.root}: manifest field {field} {problem}; re-export the artifact")

    def get(self, d: dict, key: str, prefix: str, required: bool = True):
        if key not in d:
            if required:
                self.fail(prefix + key, "is missing")
            return None
        return d[key]

    def obj(self, value, field):
        if not isinstance(value, dict):
            self.fail(field, f"must be an object, got {_show(value)}")
        return value

    def int_(self, value, field, lo=None, hi=MAX_DIM, null=False):
        if value is None and null:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(field, f"must be an integer{' or null' if null else ''}, got {_show(value)}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            self.fail(field, f"must be in [{lo}, {hi}], got {value}")
        return value

    def float_(self, value, field, lo=None, hi=None, lo_open=False):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(field, f"must be a finite number, got {_show(value)}")
        if lo is not None and (value < lo or (lo_open and value == lo)):
            self.fail(field, f"must be {'>' if lo_open else '>='} {lo}, got {value}")
        if hi is not None and value > hi:
            self.fail(field, f"must be <= {hi}, got {value}")
        return float(value)

    def bool_(self, value, field):
        if not isinstance(value, bool):
            self.fail(field, f"must be true or false, got {_show(value)}")
        return value

    def str_(self, value, field, empty=True):
        if not isinstance(value, str) or (not empty and not value):
            self.fail(field, f"must be a {'' if empty else 'non-empty '}string, got {_show(value)}")
        return value

    def enum(self, value, field, choices, null=False):
        if (value is None and null) or (isinstance(value, str) and value in choices):
            return value
        self.fail(field, f"must be one of {', '.join(choices)}{' or null' if null else ''}, got {_show(value)}")


def _show(value) -> str:
    s = json.dumps(value, allow_nan=True, default=str) if not isinstance(value, str) else repr(value)
    return s if len(s) <= 40 else s[:37] + "..."


def _check_path(s: _Schema, root: Path | None, name, field: str) -> str:
    """A file name in the manifest: relative, no `..`, and (when root is given) resolving inside root."""
    s.str_(name, field, empty=False)
    p = PurePosixPath(name)
    if "\\" in name or "\x00" in name or p.is_absolute() or ".." in p.parts or name != p.as_posix() \
            or name in (MANIFEST, DIGEST):
        s.fail(field, f"must be a plain relative path inside the artifact, got {_show(name)}")
    if root is not None:
        real_root = root.resolve()
        target = (root / name).resolve()
        if target != real_root and real_root not in target.parents:
            s.fail(field, f"{_show(name)} resolves outside the artifact (a symlink out?)")
    return name


def validate_manifest(m, root: Path | None = None, require_passed: bool = True,
                      require_hashes: bool = True) -> dict:
    """Check the manifest's schema: types, enums, ranges, cross-field consistency, paths inside root.
    Raises a one-line EdgevrError naming the field."""
    s = _Schema(root)
    where = f"artifact {root}"
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise EdgevrError(f"{where}: manifest.json is not an edgevr artifact manifest")
    version = m.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version > MANIFEST_VERSION or version < 1:
        raise EdgevrError(f"{where}: manifest version {version!r} is not supported by this edgevr "
                          f"(it reads version {MANIFEST_VERSION}); re-export it or upgrade edgevr")
    bb = s.obj(s.get(m, "backbone", ""), "backbone")
    g = lambda key, required=True: s.get(bb, key, "backbone.", required)  # noqa: E731
    kind = s.str_(g("kind"), "backbone.kind", empty=False)  # the exporting adapter's family: what the runtime needs is the spec below
    s.str_(g("name"), "backbone.name")
    for key in ("llm_width", "vision_width", "n_layers", "n_kv_heads", "head_dim", "vocab"):
        s.int_(g(key), f"backbone.{key}", lo=1)
    vocab = bb["vocab"]
    s.int_(g("slots"), "backbone.slots", lo=1, hi=64)
    s.int_(g("merge_size"), "backbone.merge_size", lo=1, hi=64)
    s.int_(g("image_token_id"), "backbone.image_token_id", lo=0, hi=vocab - 1)
    eos = g("eos_ids")
    if not isinstance(eos, list) or not eos:
        s.fail("backbone.eos_ids", f"must be a non-empty list of token ids, got {_show(eos)}")
    for i, e in enumerate(eos):
        s.int_(e, f"backbone.eos_ids[{i}]", lo=0, hi=vocab - 1)
    # the attention spec (edgevr.index.AttentionSpec), which the runtime builds positions and masks from
    mrope = s.bool_(g("mrope"), "backbone.mrope")
    s.bool_(g("bidirectional_images"), "backbone.bidirectional_images")
    s.int_(g("sliding_window"), "backbone.sliding_window", lo=1, hi=None, null=True)
    if "params" in bb:
        s.int_(bb["params"], "backbone.params", lo=0, hi=None)

    order = s.enum(s.get(m, "order", ""), "order", ORDERS)
    s.enum(m.get("pass2_layout", LEGACY_LAYOUT), "pass2_layout", PASS2_LAYOUTS)
    ablation = s.enum(s.get(m, "ablation", ""), "ablation", ABLATIONS, null=True)

    files = s.obj(s.get(m, "files", ""), "files")
    missing = [k for k in REQUIRED_FILES if k not in files]
    if missing:
        raise EdgevrError(f"{where}: manifest lists no {', '.join(missing)} file")
    for key, name in files.items():
        if key not in REQUIRED_FILES + OPTIONAL_FILES:
            roles = ", ".join(REQUIRED_FILES + OPTIONAL_FILES)
            s.fail(f"files.{key}", f"is not a file role this edgevr knows ({roles})")
        _check_path(s, root, name, f"files.{key}")

    r = s.get(m, "reasoner", "", required=False)
    if ablation == "duplicate_image":
        if r is not None or "reasoner" in files:
            s.fail("reasoner", "must be null for the duplicate_image ablation (it runs no reasoner)")
    else:
        if r is None or "reasoner" not in files:
            s.fail("reasoner", f"is missing: ablation {ablation} needs a reasoner (files.reasoner and its config)")
        s.obj(r, "reasoner")
        gr = lambda key, required=True: s.get(r, key, "reasoner.", required)  # noqa: E731
        if s.str_(gr("backbone"), "reasoner.backbone") != kind:
            s.fail("reasoner.backbone", f"{_show(r['backbone'])} does not match backbone.kind {kind!r}")
        for key in ("llm_width", "vision_width", "slots"):
            if s.int_(gr(key), f"reasoner.{key}", lo=1) != bb[key]:
                s.fail(f"reasoner.{key}", f"{r[key]} does not match backbone.{key} {bb[key]}")
        s.int_(gr("hidden"), "reasoner.hidden", lo=1)
        s.float_(gr("dropout"), "reasoner.dropout", lo=0.0, hi=0.999)
        if s.bool_(gr("no_mlp"), "reasoner.no_mlp") != (ablation == "no_mlp"):
            s.fail("reasoner.no_mlp", f"is {str(r['no_mlp']).lower()} but the ablation is {ablation}")
        if s.enum(gr("order", required=False) or order, "reasoner.order", ORDERS) != order:
            s.fail("reasoner.order", f"{_show(r['order'])} does not match the manifest's order {order!r}")
        s.int_(gr("version", required=False) or 1, "reasoner.version", lo=1, hi=1)

    seq = s.obj(s.get(m, "sequence", ""), "sequence")
    for key in ("placeholder", "image_token"):
        s.str_(s.get(seq, key, "sequence."), f"sequence.{key}", empty=False)
    for key in ("span_prefix", "span_suffix", "cue"):
        s.str_(s.get(seq, key, "sequence."), f"sequence.{key}")
    tv = s.obj(s.get(seq, "template_vars", "sequence."), "sequence.template_vars")
    for key, value in tv.items():
        if not isinstance(key, str) or not key.isidentifier() or key in ("messages", "add_generation_prompt"):
            s.fail("sequence.template_vars", f"has a key that is not a name: {_show(key)}")
        if not (isinstance(value, str) or (isinstance(value, list) and all(isinstance(v, str) for v in value))):
            s.fail(f"sequence.template_vars.{key}", f"must be a string or a list of strings, got {_show(value)}")
    mp = s.get(seq, "max_positions", "sequence.", required=False)
    s.int_(mp, "sequence.max_positions", lo=2, hi=None, null=True)

    pp = s.obj(s.get(m, "preprocess", ""), "preprocess")
    pk = s.enum(s.get(pp, "kind", "preprocess."), "preprocess.kind", tuple(PROCESSORS))
    if mrope and pk != "qwen":
        s.fail("preprocess.kind", f"{pk!r} does not fit backbone.mrope (M-RoPE positions need the image grids of "
                                  f"preprocess kind 'qwen')")
    gp = lambda key, required=True: s.get(pp, key, "preprocess.", required)  # noqa: E731
    for key in ("image_mean", "image_std"):
        v = gp(key)
        if not isinstance(v, list) or len(v) != 3:
            s.fail(f"preprocess.{key}", f"must be a list of 3 numbers, got {_show(v)}")
        for i, x in enumerate(v):
            if key == "image_std":
                s.float_(x, f"preprocess.{key}[{i}]", lo=0.0, lo_open=True)
            else:
                s.float_(x, f"preprocess.{key}[{i}]")
    s.float_(gp("rescale_factor"), "preprocess.rescale_factor", lo=0.0, lo_open=True)
    s.int_(gp("resample"), "preprocess.resample", lo=0, hi=5)
    known = {"kind", "image_mean", "image_std", "rescale_factor", "resample"}
    if pk == "qwen":
        known |= {"min_pixels", "max_pixels", "patch_size", "temporal_patch_size", "merge_size", "window_size"}
        s.int_(gp("min_pixels"), "preprocess.min_pixels", lo=1, hi=None)
        s.int_(gp("max_pixels"), "preprocess.max_pixels", lo=pp["min_pixels"], hi=1 << 31)
        s.int_(gp("patch_size"), "preprocess.patch_size", lo=1, hi=1024)
        s.int_(gp("temporal_patch_size"), "preprocess.temporal_patch_size", lo=1, hi=64)
        if s.int_(gp("merge_size"), "preprocess.merge_size", lo=1, hi=64) != bb["merge_size"]:
            s.fail("preprocess.merge_size", f"{pp['merge_size']} does not match backbone.merge_size {bb['merge_size']}")
        s.int_(gp("window_size", required=False) or 0, "preprocess.window_size", lo=0, hi=1 << 20)
    else:
        known |= {"size", "patches_side", "tokens_side"}
        s.int_(gp("size"), "preprocess.size", lo=1, hi=1 << 15)
        ps = s.int_(gp("patches_side"), "preprocess.patches_side", lo=1, hi=pp["size"])
        ts = s.int_(gp("tokens_side"), "preprocess.tokens_side", lo=1, hi=ps)
        if ps % ts:
            s.fail("preprocess.tokens_side", f"{ts} does not divide preprocess.patches_side {ps}")
    unknown = sorted(set(pp) - known)
    if unknown:
        s.fail("preprocess", f"has unknown keys: {', '.join(map(str, unknown))}")

    if require_hashes:
        want = s.obj(s.get(m, "sha256", ""), "sha256")
        for name, digest in want.items():
            _check_path(s, root, name, f"sha256[{_show(name)}]")
            if not isinstance(digest, str) or len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                s.fail(f"sha256[{_show(name)}]", f"must be a 64-digit hex sha256, got {_show(digest)}")
        for name in sorted(set(files.values()) - set(want)):
            raise EdgevrError(f"{where}: {name} has no sha256 in the manifest")

    if require_passed:
        check_passed(m, root)
    return m


def check_passed(m: dict, root) -> None:
    """`validation.passed` must be true: an artifact that failed its export gate is not run."""
    v = m.get("validation")
    if not isinstance(v, dict) or "passed" not in v:
        raise EdgevrError(f"artifact {root}: the manifest has no validation report; re-export the artifact")
    if v["passed"] is not True:
        why = v.get("failures")
        why = "; ".join(str(x) for x in why) if isinstance(why, list) and why else "no reason recorded"
        raise EdgevrError(f"artifact {root} failed its export validation ({why}); it is not run: re-export it "
                          f"(with other quantisation settings or thresholds)")


def _reject_nan(token: str):
    raise ValueError(f"{token} is not allowed")


def read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_nan)
    except (json.JSONDecodeError, ValueError) as e:  # UnicodeDecodeError is a ValueError
        raise EdgevrError(f"{what} is not valid JSON ({' '.join(str(e).split())})") from None
    except OSError as e:
        raise EdgevrError(f"{what} cannot be read ({e.strerror or e})") from None


LEGACY_LAYOUT = "suffix"  # the pass-2 layout of every artifact exported before the manifest recorded one


# What --backend onnx cannot change (the artifact is the model, its reasoner, its weights' types), with each flag's
# default: a run that sets one is refused, never silently run as exported.
TORCH_ONLY = {"model": (DEFAULT_MODEL, "small-qwen2.5-vl"), "reasoner": ("auto", "random:0"), "dtype": ("fp32",),
              "quant": ("none",), "seed": (0,)}


def refuse_torch_flags(manifest: dict | None = None, **given) -> None:
    """One line naming each flag an artifact cannot honour: the torch-only ones (a --model naming the model it was
    exported from is fine), and an order / ablation other than the artifact's own (`manifest`; image_first and no
    ablation are the flags' defaults, so they say nothing)."""
    own = {"model": (manifest or {}).get("backbone", {}).get("name")}  # the model the artifact was exported from
    bad = [k for k, v in given.items()
           if k in TORCH_ONLY and v is not None and v not in TORCH_ONLY[k] and v != own.get(k)]
    if manifest is not None:
        for k, default in (("order", "image_first"), ("ablation", None)):
            v = given.get(k, default)
            if v != default and v != manifest.get(k, default):
                bad.append(k)
    if bad:
        flags = ", ".join("--" + k.replace("_", "-") for k in bad)
        raise EdgevrError(f"--backend onnx runs the artifact as it was exported: {flags} cannot apply to it (use "
                          f"--backend torch, or export an artifact with what you want)")


def artifact_layout(manifest: dict, wanted: str | None = None) -> str:
    """The artifact's pass-2 layout; `wanted` (a run's explicit choice) must be it."""
    have = manifest.get("pass2_layout", LEGACY_LAYOUT)
    if wanted is not None and wanted != have:
        raise EdgevrError(f"the artifact was exported for pass-2 layout {have}, not {wanted}; re-export it with "
                          f"--pass2-layout {wanted} or leave the flag out")
    return have


def load_manifest(artifact: str | Path, backbone: str | None = None, check_hashes: bool = True,
                  require_passed: bool | None = None) -> dict:
    """Read and check ART/manifest.json: the schema, that every path stays inside the artifact, and (check_hashes)
    that the manifest matches manifest.sha256 and every file is there, untouched, and nothing unlisted was added.
    require_passed (default: check_hashes) refuses an artifact whose export validation failed.
    check_hashes=False is for an artifact under construction (the exporter's own validation) or a quick look
    before a full load."""
    root = Path(artifact) if artifact is not None else None
    if root is None or not root.is_dir():
        raise EdgevrError(f"artifact {artifact!r} is not a directory (make one with `edgevr export`)")
    if require_passed is None:
        require_passed = check_hashes
    mf = root / MANIFEST
    if mf.is_symlink() or (root / DIGEST).is_symlink():
        raise EdgevrError(f"artifact {root}: {MANIFEST} and {DIGEST} must be plain files, not symlinks")
    if not mf.is_file():
        raise EdgevrError(f"artifact {root}: no manifest.json (an incomplete or failed export?)")
    m = read_json(mf, f"artifact {root}: manifest.json")
    validate_manifest(m, root, require_passed=False, require_hashes=check_hashes)  # the gate is checked last
    kind = m["backbone"]["kind"]
    if backbone is not None and backbone not in (kind, m["backbone"].get("name")):
        raise EdgevrError(f"artifact {root} holds backbone {kind!r} ({m['backbone'].get('name')}), "
                          f"not {backbone!r}")
    if check_hashes:
        dg = root / DIGEST
        if not dg.is_file():
            raise EdgevrError(f"artifact {root}: no {DIGEST} (exported by an older edgevr, or incomplete); "
                              f"re-export the artifact")
        try:
            with open(dg, "rb") as f:
                recorded = f.read(256).decode("ascii").split()
        except (OSError, ValueError):
            recorded = []
        if not recorded or recorded[0] != manifest_digest(m):
            raise EdgevrError(f"artifact {root}: manifest.json does not match {DIGEST} (modified or corrupt); "
                              f"re-export the artifact")
        for name, digest in sorted(m["sha256"].items()):
            p = root / name
            if not p.is_file():
                raise EdgevrError(f"artifact {root}: {name} is missing")
            if sha256(p) != digest:
                raise EdgevrError(f"artifact {root}: {name} does not match its sha256 in the manifest "
                                  f"(modified or corrupt); re-export the artifact")
        extra = set(list_files(root)) - set(m["sha256"])
        if extra:
            raise EdgevrError(f"artifact {root}: files not in the manifest: {', '.join(sorted(extra))}")
    if require_passed:
        check_passed(m, root)
    return m
