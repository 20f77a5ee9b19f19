"""JSONL readers for training and evaluation data, and a forgiving image loader.

Every bad row raises EdgevrError("path:line: problem"); with skip_bad=True bad rows are skipped
and counted in Loaded.skipped instead. Some problems are never skippable: a missing or empty
file, or a file where no row survives.

Training formats, detected per file from its first JSON row:
  visual_cot  {"question", "answer", "full_answer", "thought", "bboxs", "image"}; the target is
              full_answer (falling back to answer); image is relative to image_root; the
              chain-of-thought and boxes are not used (the loop is trained on the answer)
  intentions  our synthetic rows {"image", "question", "options", "answer": int, ...}; the prompt
              is format_mcq(question, options) and the target is the letter and the caption,
              e.g. "B) The person on the left is waiting patiently for their turn."
  generic     {"image", "question", "answer"}; image is relative to image_root
image_root defaults to the JSONL file's folder; intentions images are always relative to it.

Evaluation formats:
  intentions  {"image", "question", "options": [4 str], "answer": 0-3, "label"?}
  mementos    {"images": [paths], "description": str}
"""

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

from PIL import Image

from edgevr.errors import EdgevrError
from edgevr.synth import format_mcq


@dataclass
class TrainRecord:
    image_path: Path  # the first (or only) image
    prompt: str
    answer: str
    source_line: str  # "path:line"
    frames: list | None = None  # a row's `images: [...]`: all k images of one prompt, in order

    @property
    def image_paths(self) -> list[Path]:
        return list(self.frames) if self.frames else [self.image_path]


@dataclass
class IntentionRecord:
    image_path: Path
    question: str
    options: list[str]
    answer: int
    label: str | None
    source_line: str
    who: str | None = None  # people-split rows: how the question names the asked person
    others: tuple = ()  # ... and how it would name each other person of the scene (the mismatched question)


@dataclass
class MementosRecord:
    image_paths: list[Path]
    description: str
    source_line: str


@dataclass
class Loaded:
    records: list
    skipped: int = 0
    format: str = ""

    def __iter__(self):
        return iter(self.records)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i):
        return self.records[i]


class BadRow(Exception):
    """A problem with one row; the reader turns it into EdgevrError or a skip."""


def _rows(path: Path):
    """(line number, parsed value or BadRow) for each non-blank line."""
    if not path.is_file():
        raise EdgevrError(f"{path}: file not found")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise EdgevrError(f"{path}: cannot read: {e}") from None
    if not any(line.strip() for line in lines):
        raise EdgevrError(f"{path}: file is empty")
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            yield lineno, json.loads(line)
        except json.JSONDecodeError as e:
            yield lineno, BadRow(f"invalid JSON ({e.msg} at column {e.colno})")


def _read(path, parse, skip_bad: bool, fmt: str = "") -> Loaded:
    path = Path(path)
    out = Loaded(records=[], format=fmt)
    for lineno, row in _rows(path):
        where = f"{path}:{lineno}"
        try:
            if isinstance(row, BadRow):
                raise row
            if not isinstance(row, dict):
                raise BadRow(f"expected a JSON object, got {type(row).__name__}")
            out.records.append(parse(row, where))
        except BadRow as e:
            if not skip_bad:
                raise EdgevrError(f"{where}: {e}") from None
            out.skipped += 1
    if not out.records:
        raise EdgevrError(f"{path}: no usable rows ({out.skipped} bad rows skipped)")
    return out


def _text(row: dict, key: str, required: bool = True) -> str:
    value = row.get(key)
    if value is None and not required:
        return ""
    if not isinstance(value, str) or (required and not value.strip()):
        raise BadRow(f"'{key}' must be a non-empty string")
    return value.strip()


def _image(root: Path, value) -> Path:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if not isinstance(value, str) or not value.strip():
        raise BadRow("'image' must be a non-empty path")
    p = Path(value) if os.path.isabs(value) else root / value
    if not p.is_file():
        raise BadRow(f"image not found: {p}")
    if not os.access(p, os.R_OK):
        raise BadRow(f"image not readable: {p}")
    if p.stat().st_size == 0:
        raise BadRow(f"image file is empty: {p}")
    return p


def _images(root: Path, row: dict) -> tuple[Path, list | None]:
    """A row's `image` (one path) or `images` (a list of k paths, one prompt): (first, all or None)."""
    value = row.get("images")
    if value is None:
        return _image(root, row.get("image")), None
    if "image" in row:
        raise BadRow("give 'image' or 'images', not both")
    if not isinstance(value, list) or not value:
        raise BadRow("'images' must be a non-empty list of paths")
    paths = [_image(root, v) for v in value]
    return paths[0], (paths if len(paths) > 1 else None)


def _options(row: dict, n: int | None = 4) -> tuple[list[str], int]:
    options = row.get("options")
    if not isinstance(options, list) or not all(isinstance(o, str) and o.strip() for o in options):
        raise BadRow("'options' must be a list of non-empty strings")
    if n is not None and len(options) != n:
        raise BadRow(f"expected {n} options, got {len(options)}")
    answer = row.get("answer")
    if isinstance(answer, bool) or not isinstance(answer, int):
        raise BadRow(f"'answer' must be an option index, got {answer!r}")
    if not 0 <= answer < len(options):
        raise BadRow(f"answer {answer} out of range 0-{len(options) - 1}")
    return [o.strip() for o in options], answer


def detect_train_format(row: dict) -> str:
    if "options" in row:
        return "intentions"
    if any(k in row for k in ("full_answer", "thought", "bboxs")):
        return "visual_cot"
    return "generic"


def read_train(path, image_root=None, skip_bad: bool = False) -> Loaded:
    """TrainRecords from one JSONL file in any training format (see module docstring)."""
    path = Path(path)
    root = Path(image_root) if image_root is not None else path.parent
    fmt = next((detect_train_format(r) for _, r in _rows(path) if isinstance(r, dict)), "generic")

    def parse(row: dict, where: str) -> TrainRecord:
        if fmt == "intentions":
            options, answer = _options(row, n=None)
            question = _text(row, "question")
            first, frames = _images(path.parent, row)
            return TrainRecord(first, format_mcq(question, options), f"{chr(65 + answer)}) {options[answer]}", where,
                               frames)
        question = _text(row, "question")
        first, frames = _images(root, row)
        if fmt == "visual_cot":
            target = _text(row, "full_answer", required=False) or _text(row, "answer")
            return TrainRecord(first, question, target, where, frames)
        return TrainRecord(first, question, _text(row, "answer"), where, frames)

    return _read(path, parse, skip_bad, fmt)


def read_train_files(paths, image_root=None, skip_bad: bool = False) -> Loaded:
    out = Loaded(records=[], format="mixed")
    for p in paths:
        part = read_train(p, image_root=image_root, skip_bad=skip_bad)
        out.records += part.records
        out.skipped += part.skipped
    return out


def check_images(loaded: Loaded, skip_bad: bool = False, what: str = "data") -> Loaded:
    """Decodes every image of every record once (load_image: unreadable, empty or truncated files, extreme aspect
    ratios): the first bad one is a one-line EdgevrError, or with skip_bad its row is dropped and counted in
    loaded.skipped. Returns loaded (changed in place)."""
    keep = []
    for r in loaded.records:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a downscale note comes again when the image is used
                for p in getattr(r, "image_paths", None) or [r.image_path]:
                    load_image(p)
        except EdgevrError as e:
            if not skip_bad:
                raise EdgevrError(f"{r.source_line}: {e}") from None
            loaded.skipped += 1
            continue
        keep.append(r)
    if not keep:
        raise EdgevrError(f"{what}: no usable rows ({loaded.skipped} bad rows skipped)")
    loaded.records = keep
    return loaded


def _people(row: dict) -> tuple[str | None, tuple]:
    """(who, the other people's who-phrases) of a people-split row (edgevr.synth.PeopleSample.row), else (None, ())."""
    if "people" not in row:
        return None, ()
    from edgevr.synth import who_phrase

    people, asked, referent, who = row["people"], row.get("asked"), row.get("referent"), row.get("who")
    if not isinstance(people, list) or not all(isinstance(p, dict) and isinstance(p.get("slot"), str) and
                                               isinstance(p.get("shirt"), str) for p in people):
        raise BadRow("'people' must be a list of {slot, shirt, ...} objects")
    if not isinstance(asked, int) or isinstance(asked, bool) or not 0 <= asked < len(people):
        raise BadRow("'asked' must index 'people'")
    if referent not in ("slot", "shirt") or not isinstance(who, str) or who != who_phrase(people[asked], referent):
        raise BadRow("'who' must name people[asked] by its 'referent' (slot or shirt)")
    return who, tuple(who_phrase(p, referent) for i, p in enumerate(people) if i != asked)


def read_intentions(path, skip_bad: bool = False) -> Loaded:
    path = Path(path)

    def parse(row: dict, where: str) -> IntentionRecord:
        options, answer = _options(row, n=4)
        label = row.get("label")
        if label is not None and not isinstance(label, str):
            raise BadRow("'label' must be a string")
        return IntentionRecord(_image(path.parent, row.get("image")), _text(row, "question"), options, answer,
                               label, where, *_people(row))

    return _read(path, parse, skip_bad, "intentions")


def read_mementos(path, image_root=None, skip_bad: bool = False) -> Loaded:
    path = Path(path)
    root = Path(image_root) if image_root is not None else path.parent

    def parse(row: dict, where: str) -> MementosRecord:
        images = row.get("images")
        if not isinstance(images, list) or not images:
            raise BadRow("'images' must be a non-empty list of paths")
        return MementosRecord([_image(root, p) for p in images], _text(row, "description"), where)

    return _read(path, parse, skip_bad, "mementos")


MAX_SIDE = 4096


def _to_rgb(img: Image.Image) -> Image.Image:
    if img.mode == "RGB":
        return img
    if img.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        import numpy as np

        a = np.asarray(img, dtype=np.float64)
        top = 1.0 if img.mode == "F" and a.max(initial=0) <= 1.0 else (255.0 if a.max(initial=0) <= 255 else 65535.0)
        a = np.clip(a / top * 255.0, 0, 255).round().astype(np.uint8)
        return Image.fromarray(a, "L").convert("RGB")
    if img.mode == "P" and "transparency" in img.info:
        img = img.convert("RGBA")
    if img.mode in ("RGBA", "LA", "PA", "RGBa", "La"):
        rgba = img.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    return img.convert("RGB")


MAX_ASPECT = 200  # Qwen2-VL's smart_resize (and ours in edgevr.deploy) refuses longer/shorter side ratios above this
# The most pixels an input image may have, checked from its header before it is decoded (PIL's own bomb limit is
# 179 MP, which costs seconds and hundreds of MB to decode): 40 MP is a 8000x5000 photo. Raised with --max-pixels.
MAX_PIXELS = 40_000_000


def apply_max_pixels(args) -> None:
    """A command's --max-pixels (cliargs.add_max_pixels), for this process."""
    global MAX_PIXELS
    if getattr(args, "max_pixels", None):
        MAX_PIXELS = int(args.max_pixels)


def check_size(w, h, what: str = "image") -> None:
    """The one image gate on a size, for every entry (files, bytes, data URLs, arrays, dora frames, PIL images):
    both sides >= 1, at most MAX_ASPECT:1, at most MAX_PIXELS pixels."""
    if min(w, h) < 1:
        raise EdgevrError(f"{what}: image has no pixels ({w}x{h})")
    if max(w, h) / min(w, h) > MAX_ASPECT:
        raise EdgevrError(f"{what}: {w}x{h} image has an extreme aspect ratio ({max(w, h) / min(w, h):.0f}:1, "
                          f"at most {MAX_ASPECT}:1); crop or pad it")
    if w * h > MAX_PIXELS:
        raise EdgevrError(f"{what}: {w}x{h} image has {w * h / 1e6:.1f} MP, more than the {MAX_PIXELS / 1e6:g} MP "
                          f"limit (--max-pixels raises it)")


def _exif_upright(im: Image.Image, path) -> Image.Image:
    """Apply the EXIF orientation tag, as transformers' load_image does (PIL.ImageOps.exif_transpose). A broken
    EXIF block is not worth refusing a photo for: it is ignored with a warning."""
    from PIL import ImageOps

    try:
        return ImageOps.exif_transpose(im)
    except Exception as e:  # malformed EXIF: struct.error, SyntaxError, KeyError, ...
        warnings.warn(f"{path}: ignoring unreadable EXIF orientation ({type(e).__name__})", stacklevel=3)
        return im


def load_image(path, max_side: int = MAX_SIDE) -> Image.Image:
    """An RGB image from a file, as decode_image makes it."""
    path = Path(path)
    if not path.is_file():
        raise EdgevrError(f"{path}: image not found")
    if path.stat().st_size == 0:
        raise EdgevrError(f"{path}: image file is empty (0 bytes)")
    return decode_image(lambda: path, str(path), max_side)


def decode_bytes(data: bytes, what: str = "image", max_side: int = MAX_SIDE) -> Image.Image:
    """An RGB image from encoded bytes (PNG, JPEG, ...), exactly as load_image makes the same file."""
    import io

    if not data:
        raise EdgevrError(f"{what}: the image is empty (0 bytes)")
    return decode_image(lambda: io.BytesIO(data), what, max_side)


def decode_image(source, what: str, max_side: int = MAX_SIDE) -> Image.Image:
    """source() opens the encoded image afresh. RGB, upright (EXIF orientation applied); transparency is
    composited on white and images with a side longer than max_side are downscaled (with a warning).
    Undecodable data and extreme aspect ratios (above MAX_ASPECT:1) raise a one-line EdgevrError."""
    try:
        with Image.open(source()) as probe:
            check_size(*probe.size, what)  # from the header, before any pixel is decoded
            probe.verify()
        with Image.open(source()) as im:
            im.load()
            up = _exif_upright(im, what)
            img = _to_rgb(up)
            if img is im:
                img = im.copy()
    except Image.DecompressionBombError as e:
        raise EdgevrError(f"{what}: image too large to decode safely: {e}") from None
    except Image.UnidentifiedImageError:
        raise EdgevrError(f"{what}: cannot read image: not an image format PIL can decode") from None
    except (OSError, SyntaxError, ValueError) as e:
        msg = " ".join(str(e).split()) or type(e).__name__
        raise EdgevrError(f"{what}: cannot read image: {msg}") from None
    w, h = img.size
    check_size(w, h, what)  # EXIF may have turned it
    if max(w, h) > max_side:
        scale = max_side / max(w, h)
        new = (max(1, round(w * scale)), max(1, round(h * scale)))
        warnings.warn(f"{what}: {w}x{h} image downscaled to {new[0]}x{new[1]} (max side {max_side})", stacklevel=2)
        img = img.resize(new, Image.LANCZOS)
    return img


def resize_to_height(img: Image.Image, h: int = 360) -> Image.Image:
    if h < 1:
        raise EdgevrError(f"resize_to_height: height must be >= 1, got {h}")
    w = max(1, round(img.width * h / img.height))
    if (w, h) == img.size:
        return img
    return img.resize((w, h), Image.LANCZOS)
