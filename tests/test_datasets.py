import json
import warnings

import numpy as np
import pytest
from PIL import Image

from edgevr.datasets import (TrainRecord, load_image, read_intentions, read_mementos, read_train,
                             read_train_files, resize_to_height)
from edgevr.errors import EdgevrError
from edgevr.synth import format_mcq, write_dataset


def write_jsonl(path, rows):
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return path


@pytest.fixture
def img_dir(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for name in ("a.png", "b.png", "c.png"):
        Image.new("RGB", (8, 6), (10, 20, 30)).save(d / name)
    return d


OPTIONS = ["waits", "waves", "leaves", "sits"]


# ---- training rows


def test_generic_rows(tmp_path, img_dir):
    f = write_jsonl(tmp_path / "g.jsonl", [{"image": "imgs/a.png", "question": "What colour?", "answer": "blue"}])
    loaded = read_train(f)
    assert loaded.format == "generic" and loaded.skipped == 0
    (rec,) = loaded
    assert rec.image_path == img_dir / "a.png"
    assert (rec.prompt, rec.answer) == ("What colour?", "blue")
    assert rec.source_line == f"{f}:1"


def test_visual_cot_rows_use_image_root_and_full_answer(tmp_path, img_dir):
    rows = [
        {"question": "What is on the sign?", "answer": "stop", "full_answer": "The sign says stop.",
         "thought": "Look at the sign.", "bboxs": [[1, 2, 5, 6]], "image": "b.png"},
        {"question": "Colour?", "answer": "red", "full_answer": "", "thought": "", "bboxs": [], "image": "c.png"},
    ]
    f = write_jsonl(tmp_path / "viscot.jsonl", rows)
    loaded = read_train(f, image_root=img_dir)
    assert loaded.format == "visual_cot"
    first, second = loaded
    assert first == TrainRecord(img_dir / "b.png", "What is on the sign?", "The sign says stop.", f"{f}:1")
    assert second.answer == "red"  # falls back to the short answer


def test_synthetic_train_rows_become_mcq_prompts(tmp_path):
    write_dataset(tmp_path, n=5, seed=0, size=(64, 36))
    rows = [json.loads(line) for line in (tmp_path / "train.jsonl").read_text().splitlines()]
    loaded = read_train(tmp_path / "train.jsonl")
    assert loaded.format == "intentions" and len(loaded) == len(rows) == 4
    for rec, row in zip(loaded, rows):
        assert rec.prompt == format_mcq(row["question"], row["options"])
        assert rec.answer == f"{'ABCD'[row['answer']]}) {row['answer_text']}"
        assert rec.image_path == tmp_path / row["image"]


@pytest.mark.parametrize("row, problem", [
    ('{"image": "imgs/a.png", "question": "q", ', "invalid JSON"),
    ({"image": "imgs/missing.png", "question": "q", "answer": "a"}, "image not found"),
    ({"image": "imgs/a.png", "question": "  ", "answer": "a"}, "'question'"),
    ({"image": "imgs/a.png", "question": "q", "answer": ""}, "'answer'"),
    ({"image": "imgs/a.png", "question": "q"}, "'answer'"),
    ({"question": "q", "answer": "a"}, "'image'"),
    ('["not", "an", "object"]', "JSON object"),
])
def test_bad_training_row_names_file_and_line(tmp_path, img_dir, row, problem):
    good = {"image": "imgs/a.png", "question": "q", "answer": "a"}
    f = write_jsonl(tmp_path / "t.jsonl", [good, "", row, good])
    with pytest.raises(EdgevrError) as exc:
        read_train(f)
    msg = str(exc.value)
    assert msg.startswith(f"{f}:3: ") and problem in msg and "\n" not in msg


def test_empty_image_file_is_a_bad_row(tmp_path, img_dir):
    (img_dir / "empty.png").write_bytes(b"")
    f = write_jsonl(tmp_path / "t.jsonl", [{"image": "imgs/empty.png", "question": "q", "answer": "a"}])
    with pytest.raises(EdgevrError, match=r"t\.jsonl:1: image file is empty"):
        read_train(f)


def test_skip_bad_counts(tmp_path, img_dir):
    good = {"image": "imgs/a.png", "question": "q", "answer": "a"}
    rows = [good, "{oops", {"image": "imgs/nope.png", "question": "q", "answer": "a"}, good,
            {"image": "imgs/a.png", "question": "", "answer": "a"}]
    loaded = read_train(write_jsonl(tmp_path / "t.jsonl", rows), skip_bad=True)
    assert (len(loaded), loaded.skipped) == (2, 3)
    assert [r.source_line.rsplit(":", 1)[1] for r in loaded] == ["1", "4"]


def test_all_rows_bad_is_an_error_even_when_skipping(tmp_path, img_dir):
    f = write_jsonl(tmp_path / "t.jsonl", ["{oops", "{oops"])
    with pytest.raises(EdgevrError, match="no usable rows"):
        read_train(f, skip_bad=True)


def test_read_train_files_concatenates(tmp_path, img_dir):
    a = write_jsonl(tmp_path / "a.jsonl", [{"image": "imgs/a.png", "question": "q1", "answer": "x"}])
    b = write_jsonl(tmp_path / "b.jsonl", [{"image": "imgs/b.png", "question": "q2", "answer": "y"}, "{bad"])
    loaded = read_train_files([a, b], skip_bad=True)
    assert [r.prompt for r in loaded] == ["q1", "q2"] and loaded.skipped == 1


# ---- eval rows


def test_intentions_rows(tmp_path, img_dir):
    f = write_jsonl(tmp_path / "i.jsonl", [
        {"image": "imgs/a.png", "question": "What?", "options": OPTIONS, "answer": 2, "label": "leave"},
        {"image": "imgs/b.png", "question": "What?", "options": OPTIONS, "answer": 0},
    ])
    first, second = read_intentions(f)
    assert (first.options, first.answer, first.label) == (OPTIONS, 2, "leave")
    assert second.label is None and second.image_path == img_dir / "b.png"
    assert second.source_line == f"{f}:2"


@pytest.mark.parametrize("change, problem", [
    ({"options": OPTIONS[:3]}, "expected 4 options, got 3"),
    ({"options": OPTIONS + ["runs"]}, "expected 4 options, got 5"),
    ({"answer": 4}, "answer 4 out of range 0-3"),
    ({"answer": -1}, "out of range"),
    ({"answer": "B"}, "'answer' must be an option index"),
    ({"answer": True}, "'answer' must be an option index"),
    ({"image": "imgs/zzz.png"}, "image not found"),
])
def test_bad_intentions_rows(tmp_path, img_dir, change, problem):
    good = {"image": "imgs/a.png", "question": "What?", "options": OPTIONS, "answer": 1}
    f = write_jsonl(tmp_path / "i.jsonl", [good, {**good, **change}])
    with pytest.raises(EdgevrError) as exc:
        read_intentions(f)
    assert str(exc.value).startswith(f"{f}:2: ") and problem in str(exc.value)
    loaded = read_intentions(f, skip_bad=True)
    assert (len(loaded), loaded.skipped) == (1, 1)


def test_synthetic_test_split_reads_as_intentions(tmp_path):
    write_dataset(tmp_path, n=10, seed=2, size=(64, 36))
    loaded = read_intentions(tmp_path / "test.jsonl")
    assert len(loaded) == 1 and loaded[0].label is not None


def test_mementos_rows(tmp_path, img_dir):
    f = write_jsonl(tmp_path / "m.jsonl", [
        {"images": ["imgs/a.png", "imgs/b.png"], "description": "A dog runs."},
        {"images": [], "description": "x"},
        {"images": ["imgs/a.png", "imgs/gone.png"], "description": "x"},
        {"images": ["imgs/a.png"], "description": ""},
    ])
    with pytest.raises(EdgevrError, match=r"m\.jsonl:2: 'images'"):
        read_mementos(f)
    loaded = read_mementos(f, skip_bad=True)
    assert loaded.skipped == 3
    assert loaded[0].image_paths == [img_dir / "a.png", img_dir / "b.png"]
    assert loaded[0].description == "A dog runs."


@pytest.mark.parametrize("reader", [read_intentions, read_mementos, read_train])
@pytest.mark.parametrize("content", ["", "\n\n  \n"])
def test_empty_file_is_always_an_error(tmp_path, reader, content):
    f = tmp_path / "empty.jsonl"
    f.write_text(content)
    for skip in (False, True):
        with pytest.raises(EdgevrError, match="file is empty"):
            reader(f, skip_bad=skip)


def test_missing_file(tmp_path):
    with pytest.raises(EdgevrError, match="file not found"):
        read_intentions(tmp_path / "nope.jsonl")


# ---- images


@pytest.mark.parametrize("mode", ["L", "RGBA", "CMYK", "P", "I;16", "1", "LA"])
def test_load_image_converts_modes_to_rgb(tmp_path, mode):
    src = Image.new("RGB", (10, 8), (200, 100, 50)).convert(mode)
    ext = "tiff" if mode == "CMYK" else "png"
    src.save(tmp_path / f"x.{ext}")
    img = load_image(tmp_path / f"x.{ext}")
    assert img.mode == "RGB" and img.size == (10, 8)


def test_rgba_is_composited_on_white(tmp_path):
    a = np.zeros((4, 4, 4), np.uint8)
    a[:2] = (255, 0, 0, 255)  # opaque red top half, transparent bottom half
    Image.fromarray(a, "RGBA").save(tmp_path / "t.png")
    px = np.asarray(load_image(tmp_path / "t.png"))
    assert (px[0, 0] == (255, 0, 0)).all() and (px[3, 3] == (255, 255, 255)).all()


def test_sixteen_bit_grey_keeps_its_range(tmp_path):
    a = np.array([[0, 65535], [32768, 65535]], np.uint16)
    Image.fromarray(a).save(tmp_path / "g.png")
    px = np.asarray(load_image(tmp_path / "g.png"))
    assert px[0, 0, 0] == 0 and px[0, 1, 0] == 255 and 120 < px[1, 0, 0] < 135


@pytest.mark.parametrize("content, problem", [
    (b"", "empty"),
    (b"this is not an image", "cannot read image"),
    (None, "image not found"),
])
def test_bad_image_files(tmp_path, content, problem):
    p = tmp_path / "bad.png"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(EdgevrError, match=problem) as exc:
        load_image(p)
    assert "\n" not in str(exc.value) and "bad.png" in str(exc.value)


def test_truncated_png_is_an_error(tmp_path):
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)).save(tmp_path / "ok.png")
    data = (tmp_path / "ok.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(EdgevrError, match="cut.png"):
        load_image(tmp_path / "cut.png")


def test_large_images_are_downscaled_with_a_warning(tmp_path):
    Image.new("RGB", (400, 100)).save(tmp_path / "wide.png")
    with pytest.warns(UserWarning, match="downscaled to 200x50"):
        img = load_image(tmp_path / "wide.png", max_side=200)
    assert img.size == (200, 50)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_image(tmp_path / "wide.png", max_side=400).size == (400, 100)


def test_resize_to_height_keeps_aspect():
    assert resize_to_height(Image.new("RGB", (1280, 720))).size == (640, 360)
    assert resize_to_height(Image.new("RGB", (100, 50)), h=36).size == (72, 36)
    with pytest.raises(EdgevrError):
        resize_to_height(Image.new("RGB", (10, 10)), h=0)
