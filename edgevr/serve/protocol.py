"""The OpenAI chat-completions request as edgevr reads it, and the error objects it answers with.

One request is one user turn with exactly one image: `messages` is a single user message whose content parts
are `text` (joined with newlines into the question) and one `image_url`: a `data:image/png|jpeg;base64,...`
URL, a local path / file:// URL under an allow-listed --image-dir, or `edgevr_frame://ID`, a frame uploaded
with POST /v1/frames. Remote URLs are never fetched. The `edgevr` object (mode, tau; frame_id instead of an
image part) picks the loop. Decoding is greedy: temperature/top_p are accepted and ignored.
Structured outputs: OpenAI's `response_format` (json_object; json_schema, always enforced whatever `strict` says)
or vLLM's `structured_outputs` (exactly one of json, regex, choice, grammar, json_object), sent by the openai
client as extra_body."""

from __future__ import annotations

import base64
import binascii
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote, urlparse

from edgevr.constraint import Constraint
from edgevr.errors import EdgevrError
from edgevr.request import Request

DATA_URL = re.compile(r"^data:(?P<mime>[\w.+-]+/[\w.+-]+)?(?P<params>(;[^;,]*)*?);base64,(?P<data>.*)$", re.S)
IMAGE_MIMES = ("image/png", "image/jpeg", "image/jpg")
FRAME_URL = "edgevr_frame://"  # an image_url naming a frame uploaded with POST /v1/frames
FRAME_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,127}$")


class ApiError(Exception):
    """An OpenAI-style error: HTTP status, message, type, param, code."""

    def __init__(self, status: int, message: str, type: str = "invalid_request_error", param: str | None = None,
                 code: str | None = None, headers: dict | None = None):
        super().__init__(message)
        self.status, self.message, self.type, self.param, self.code = status, message, type, param, code
        self.headers = headers or {}

    def body(self) -> dict:
        return {"error": {"message": self.message, "type": self.type, "param": self.param, "code": self.code}}


def bad(message: str, param: str | None = None, code: str | None = None) -> ApiError:
    return ApiError(400, message, "invalid_request_error", param, code)


@dataclass
class Limits:
    max_image_bytes: int = 10 * 2**20
    max_tokens: int = 1024  # the largest max_tokens a request may ask for
    default_max_tokens: int = 32
    image_dirs: list = field(default_factory=list)  # allow-listed folders for local image paths
    modes: tuple = ("baseline", "naive", "loop", "adaptive")
    default_mode: str = "loop"
    default_tau: float = 0.9


@dataclass
class ChatRequest:
    model: str | None
    image_bytes: bytes | None  # None: the request names an uploaded frame
    image_source: str  # "data", the local path, or "frame"
    request: Request
    stream: bool
    include_usage: bool
    frame_id: str | None = None  # edgevr_frame://ID or "edgevr": {"frame_id": ID}


def _int(body: dict, name: str, lo: int, hi: int) -> int | None:
    v = body.get(name)
    if v is None:
        return None
    if not isinstance(v, int) or isinstance(v, bool):
        raise bad(f"'{name}' must be an integer", name)
    if not lo <= v <= hi:
        raise bad(f"'{name}' must be between {lo} and {hi}, got {v}", name)
    return v


# OpenAI's sampling parameters: (lo, hi) of each number. edgevr decodes greedily whatever they say (the answer is
# the loop's); a value the OpenAI API would refuse is refused the same way.
SAMPLING = {"temperature": (0.0, 2.0), "top_p": (0.0, 1.0), "presence_penalty": (-2.0, 2.0),
            "frequency_penalty": (-2.0, 2.0)}


def _sampling(body: dict) -> None:
    for name, (lo, hi) in SAMPLING.items():
        v = body.get(name)
        if v is None:
            continue
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo <= v <= hi:
            raise bad(f"'{name}' must be a number between {lo:g} and {hi:g}, got {v!r}", name)
    seed = body.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise bad("'seed' must be an integer", "seed")
    stop = body.get("stop")
    if stop is not None and not (isinstance(stop, str) or (isinstance(stop, list) and len(stop) <= 4
                                                            and all(isinstance(x, str) for x in stop))):
        raise bad("'stop' must be a string or a list of at most 4 strings", "stop")


STRUCTURED = {"json": "json_schema", "regex": "regex", "choice": "choice", "grammar": "grammar",
              "json_object": "json_object"}  # vLLM's structured_outputs fields -> edgevr.constraint kinds


def _response_format(rf) -> Constraint | None:
    if not isinstance(rf, dict) or rf.get("type") not in ("text", "json_object", "json_schema"):
        raise bad("'response_format' must be an object with type 'text', 'json_object' or 'json_schema'",
                  "response_format")
    if rf["type"] == "text":
        return None
    if rf["type"] == "json_object":
        return Constraint.json_object()
    js = rf.get("json_schema")
    if not isinstance(js, dict) or not isinstance(js.get("name"), str) or not isinstance(js.get("schema"), dict):
        raise bad("response_format json_schema needs 'json_schema': {'name': ..., 'schema': {...}}",
                  "response_format")
    if not isinstance(js.get("strict", True), bool):
        raise bad("'response_format.json_schema.strict' must be a boolean", "response_format")
    return Constraint.json_schema(js["schema"])


def _structured(so) -> Constraint:
    if not isinstance(so, dict):
        raise bad("'structured_outputs' must be an object", "structured_outputs")
    given = {k: v for k, v in so.items() if v is not None and v is not False}
    unknown = set(given) - set(STRUCTURED)
    if unknown or len(given) != 1:
        raise bad(f"'structured_outputs' takes exactly one of {', '.join(STRUCTURED)}"
                  + (f" (unknown: {', '.join(sorted(unknown))})" if unknown else ""), "structured_outputs")
    (name, value), = given.items()
    if name == "json_object":
        return Constraint.json_object()
    return Constraint(STRUCTURED[name], value)


def parse_constraint(body: dict) -> Constraint | None:
    """The request's constraint (None: free text); a bad one is a 400 before any work."""
    rf, so = body.get("response_format"), body.get("structured_outputs")
    param = "structured_outputs" if so is not None else "response_format"
    try:
        c = None if rf is None else _response_format(rf)
        if so is not None:
            if c is not None:
                raise bad("send either 'response_format' or 'structured_outputs', not both", param)
            c = _structured(so)
    except EdgevrError as e:
        raise bad(str(e), param, "invalid_constraint") from None
    return c


def _text(s: str, where: str) -> str:
    """A string that can be encoded: JSON escapes can spell lone surrogates, which no tokenizer takes."""
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        raise bad(f"the {where} contains a lone surrogate (not valid Unicode text)", "messages",
                  "invalid_text") from None
    return s


def too_large(limits: Limits, param: str | None = "messages") -> ApiError:
    return ApiError(413, f"the image is larger than --max-image-bytes ({limits.max_image_bytes} bytes)",
                    "invalid_request_error", param, "image_too_large")


def check_frame_id(frame_id, param: str = "frame_id") -> str:
    if not isinstance(frame_id, str) or not FRAME_ID.match(frame_id):
        raise bad("a frame_id is 1-128 characters of letters, digits and . _ : - (starting with a letter or "
                  "digit)", param, "invalid_frame_id")
    return frame_id


def image_bytes(url: str, limits: Limits, param: str = "messages") -> tuple[bytes, str]:
    """(encoded bytes, "data" or the local path) of an image URL; 4xx for anything else."""
    url = url.strip()
    m = DATA_URL.match(url)
    if url.startswith("data:"):
        if m is None:
            raise bad("an image data URL must be data:image/png;base64,... or data:image/jpeg;base64,...",
                      param, "invalid_image_url")
        mime = (m.group("mime") or "").lower()
        if mime not in IMAGE_MIMES:
            raise bad(f"unsupported image type {mime or '(none)'!r}: send image/png or image/jpeg", param,
                      "invalid_image_format")
        data = re.sub(r"\s+", "", m.group("data"))
        if len(data) * 3 // 4 > limits.max_image_bytes + 3:
            raise too_large(limits, param)
        try:
            raw = base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise bad("the image data URL is not valid base64", param, "invalid_image_url") from None
        if len(raw) > limits.max_image_bytes:
            raise too_large(limits, param)
        return raw, "data"
    scheme = urlparse(url).scheme.lower()
    if scheme in ("http", "https", "ftp", "s3", "gs"):
        raise bad("remote image URLs are never fetched: send the image as a data:image/png;base64 URL (or a "
                  "local path under the server's --image-dir)", param, "remote_image_url")
    if scheme not in ("", "file") and not re.match(r"^[A-Za-z]:[\\/]", url):
        raise bad(f"unsupported image URL scheme {scheme!r}", param, "invalid_image_url")
    return _local_image(unquote(urlparse(url).path) if scheme == "file" else url, limits, param), "path"


def _local_image(path: str, limits: Limits, param: str) -> bytes:
    if "\x00" in path:
        raise bad("the image path contains a NUL character", param, "invalid_image_url")
    if not limits.image_dirs:
        raise ApiError(403, "local image paths are disabled: start the server with --image-dir DIR to allow a folder",
                       "permission_error", param, "image_path_not_allowed")
    roots = [Path(d).resolve() for d in limits.image_dirs]
    p = Path(path)
    p = (p if p.is_absolute() else roots[0] / p).resolve()
    if not any(p == r or r in p.parents for r in roots):
        raise ApiError(403, "the image path is outside the allowed --image-dir folders", "permission_error",
                       param, "image_path_not_allowed")
    if not p.is_file():
        raise bad("the image file does not exist under --image-dir", param, "image_not_found")
    if p.stat().st_size > limits.max_image_bytes:
        raise too_large(limits, param)
    return p.read_bytes()


def parse_chat(raw: bytes, limits: Limits) -> ChatRequest:
    try:
        body = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise bad(f"the request body is not valid JSON: {' '.join(str(e).split())[:200]}") from None
    if not isinstance(body, dict):
        raise bad("the request body must be a JSON object")
    model = body.get("model")
    if model is not None and not isinstance(model, str):
        raise bad("'model' must be a string", "model")
    msgs = body.get("messages")
    if not isinstance(msgs, list) or not msgs:
        raise bad("'messages' must be a non-empty list", "messages")
    if len(msgs) != 1 or not isinstance(msgs[0], dict) or msgs[0].get("role") != "user":
        raise bad("edgevr answers one user turn: 'messages' must be exactly one message with role 'user' "
                  "(one image and a question)", "messages")
    content = msgs[0].get("content")
    if isinstance(content, str):
        content = [{"type": "text", "text": content}]
    if not isinstance(content, list):
        raise bad("the message content must be a string or a list of content parts", "messages")
    texts, images = [], []
    for part in content:
        if not isinstance(part, dict):
            raise bad("every content part must be an object", "messages")
        kind = part.get("type")
        if kind == "text":
            if not isinstance(part.get("text"), str):
                raise bad("a text part needs a string 'text'", "messages")
            texts.append(_text(part["text"], "prompt"))
        elif kind == "image_url":
            iu = part.get("image_url")
            url = iu.get("url") if isinstance(iu, dict) else iu
            if not isinstance(url, str) or not url.strip():
                raise bad("an image_url part needs 'image_url': {'url': ...}", "messages", "invalid_image_url")
            images.append(_text(url, "image URL"))
        else:
            raise bad(f"unsupported content part type {kind!r}: use 'text' and 'image_url'", "messages")
    prompt = "\n".join(t for t in texts if t.strip())
    if not prompt.strip():
        raise bad("the prompt is empty: add a text part with the question", "messages", "empty_prompt")
    n = _int(body, "n", 1, 1)
    del n
    _sampling(body)
    max_tokens = _int(body, "max_completion_tokens", 1, limits.max_tokens)
    if max_tokens is None:
        max_tokens = _int(body, "max_tokens", 1, limits.max_tokens)
    stream = body.get("stream", False)
    if not isinstance(stream, bool) and stream is not None:
        raise bad("'stream' must be a boolean", "stream")
    opts = body.get("stream_options") or {}
    if not isinstance(opts, dict):
        raise bad("'stream_options' must be an object", "stream_options")
    ext = body.get("edgevr") or {}
    if not isinstance(ext, dict):
        raise bad("'edgevr' must be an object with optional 'mode', 'tau' and 'frame_id'", "edgevr")
    unknown = set(ext) - {"mode", "tau", "frame_id"}
    if unknown:
        raise bad(f"unknown edgevr option(s): {', '.join(sorted(unknown))}; use mode, tau and frame_id", "edgevr")
    if ext.get("frame_id") is not None:
        images.append(FRAME_URL + check_frame_id(ext["frame_id"], "edgevr.frame_id"))
    if not images:
        raise bad("the message has no image: add an image_url part (data:image/png;base64,... or "
                  f"{FRAME_URL}ID)", "messages", "missing_image")
    if len(images) > 1:
        raise bad(f"one image per request, got {len(images)}", "messages", "too_many_images")
    mode = ext.get("mode", limits.default_mode)
    if mode not in limits.modes:
        raise bad(f"unknown mode {mode!r}; use one of {', '.join(limits.modes)}", "edgevr.mode", "invalid_mode")
    constraint = parse_constraint(body)
    try:  # the one Request, checked once here; the Session takes it as it is
        req = Request(prompt, mode, ext.get("tau", limits.default_tau), max_tokens or limits.default_max_tokens,
                      constraint)
    except EdgevrError as e:  # the text, mode and max_tokens were checked above with their own params: tau is left
        raise (bad(f"edgevr.{e}", "edgevr.tau") if str(e).startswith("tau") else bad(str(e), "messages")) from None
    usage = bool(opts.get("include_usage", False))
    if images[0].startswith(FRAME_URL):
        fid = check_frame_id(images[0][len(FRAME_URL):], "messages")
        return ChatRequest(model, None, "frame", req, bool(stream), usage, fid)
    data, source = image_bytes(images[0], limits)
    return ChatRequest(model, data, source, req, bool(stream), usage)


def check_image(data: bytes):
    """Decoded RGB image, or a 400 for bytes that are not an image."""
    from edgevr.session import decode_image_bytes

    try:
        return decode_image_bytes(data, "image_url")
    except EdgevrError as e:
        raise bad(str(e), "messages", "invalid_image") from None
