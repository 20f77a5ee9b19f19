import argparse
import io
import json
import random

import numpy as np
import pytest

from edgevr import synth
from edgevr.errors import EdgevrError
from edgevr.synth import (BEHAVIOURS, CAPTIONS, SIDES, add_parser, format_mcq, generate, render_scene,
                          write_dataset)

SIZE = (128, 72)


def png(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def test_same_seed_gives_identical_bytes_and_different_seed_differs():
    a, b, c = generate(5, seed=3, size=SIZE), generate(5, seed=3, size=SIZE), generate(5, seed=4, size=SIZE)
    assert [png(s.image) for s in a] == [png(s.image) for s in b]
    assert [(s.options, s.answer) for s in a] == [(s.options, s.answer) for s in b]
    assert all(png(x.image) != png(y.image) for x, y in zip(a, c))


def test_default_size_and_size_argument():
    assert generate(1, seed=0)[0].image.size == (640, 360)
    img = generate(1, seed=0, size=SIZE)[0].image
    assert img.size == SIZE and img.mode == "RGB"


def test_all_behaviours_and_both_sides_appear():
    samples = generate(20, seed=0, size=SIZE)
    assert {s.label for s in samples} == set(BEHAVIOURS)
    assert {s.side for s in samples} == set(SIDES)
    assert len(BEHAVIOURS) == 5


def test_mcq_structure():
    for s in generate(25, seed=1, size=SIZE):
        assert len(s.options) == 4 and len(set(s.options)) == 4
        assert 0 <= s.answer < 4
        assert s.options[s.answer] == s.answer_text
        assert s.answer_text in [c.format(side=s.side) for c in CAPTIONS[s.label]]
        # every distractor is a caption of a different behaviour, one per behaviour, same side
        owners = [next(b for b, caps in CAPTIONS.items() if o in [c.format(side=s.side) for c in caps])
                  for o in s.options]
        assert owners[s.answer] == s.label and len(set(owners)) == 4
        assert all(f"on the {s.side}" in o for o in s.options)


def test_answer_position_is_shuffled():
    assert len({s.answer for s in generate(40, seed=2, size=SIZE)}) == 4


def test_behaviour_and_side_change_the_picture():
    # same random stream, only the behaviour (or side) differs
    imgs = {(b, side): np.asarray(render_scene(random.Random(0), b, side, SIZE), np.int16)
            for b in BEHAVIOURS for side in SIDES}
    keys = list(imgs)
    for i, k in enumerate(keys):
        for other in keys[i + 1:]:
            changed = (np.abs(imgs[k] - imgs[other]).max(axis=-1) > 40).sum()
            assert changed >= 15, (k, other)  # a raised arm at 128x72 is about 25 pixels


def test_format_mcq():
    text = format_mcq("What is the other person doing?", ["waits", "waves", "leaves", "sits"])
    lines = text.splitlines()
    assert lines[0] == "What is the other person doing?"
    assert lines[1:5] == ["A) waits", "B) waves", "C) leaves", "D) sits"]
    assert "letter" in lines[5].lower()


def test_write_dataset_splits_and_rows(tmp_path):
    counts = write_dataset(tmp_path, n=20, seed=7, size=SIZE)
    assert counts == {"train": 16, "val": 2, "test": 2}
    seen = []
    for split in ("train", "val", "test"):
        rows = [json.loads(line) for line in (tmp_path / f"{split}.jsonl").read_text().splitlines()]
        assert len(rows) == counts[split]
        for r in rows:
            assert set(r) >= {"image", "question", "options", "answer", "label", "answer_text"}
            assert r["image"].startswith("images/") and (tmp_path / r["image"]).is_file()
            assert r["options"][r["answer"]] == r["answer_text"]
            assert r["label"] in BEHAVIOURS
            seen.append(r["image"])
    assert len(seen) == len(set(seen)) == 20  # disjoint and complete
    assert len(list((tmp_path / "images").glob("*.png"))) == 20


def test_write_dataset_is_deterministic(tmp_path):
    write_dataset(tmp_path / "a", n=6, seed=1, size=SIZE)
    write_dataset(tmp_path / "b", n=6, seed=1, size=SIZE)
    for name in ("train.jsonl", "val.jsonl", "test.jsonl"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    for p in (tmp_path / "a" / "images").iterdir():
        assert p.read_bytes() == (tmp_path / "b" / "images" / p.name).read_bytes()


@pytest.mark.parametrize("splits", [(0.5, 0.5, 0.5), (1.2, -0.1, -0.1), (0.9, 0.1)])
def test_bad_splits(tmp_path, splits):
    with pytest.raises(EdgevrError, match="splits"):
        write_dataset(tmp_path, n=4, seed=0, splits=splits, size=SIZE)


def test_cli_parser_and_handler(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="edgevr")
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["data", "synth", "--out", str(tmp_path), "--n", "10", "--seed", "3", "--size", "128x72"])
    assert args.func(args) == 0
    assert sum(1 for _ in (tmp_path / "train.jsonl").open()) == 8
    assert "wrote 10 images" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        parser.parse_args(["data", "synth", "--out", str(tmp_path), "--size", "big"])


# --- the people split: the question decides whom to look at ---------------------------------------------------------
def _people(n=60, seed=3):
    return synth.generate_people(n, seed, size=(320, 180))


def test_people_split_is_deterministic_from_its_seed():
    a, b = _people(4), _people(4)
    assert [s.image.tobytes() for s in a] == [s.image.tobytes() for s in b]
    assert a[0].image.tobytes() != synth.make_people_sample(0, 4, (320, 180)).image.tobytes()


def test_the_question_names_exactly_one_present_person_and_the_answer_is_their_behaviour():
    for s in _people():
        people, asked = s.info["people"], s.info["asked"]
        assert 2 <= len(people) <= 3 and len({p["behaviour"] for p in people}) == len(people)
        assert len({p["slot"] for p in people}) == len({p["shirt"] for p in people}) == len(people)
        named = [p for p in people if synth.who_phrase(p, s.referent) == s.who]
        assert named == [people[asked]] and s.who in s.question
        assert s.label == people[asked]["behaviour"]
        assert s.options[s.answer] == s.answer_text and s.answer_text.lower().startswith(s.who)


def test_the_other_peoples_behaviours_are_the_distractors():
    def behaviour_of(option, who):  # the caption's text after its subject names its behaviour
        rest = option[len(who):]
        return next(b for b, caps in synth.CAPTIONS.items() if any(c.endswith(rest) for c in caps))

    for s in _people():
        shown = [behaviour_of(o, s.who) for o in s.options]
        assert len(s.options) == 4 and len(set(shown)) == 4
        assert shown[s.answer] == s.label
        assert {p["behaviour"] for p in s.info["people"]} <= set(shown)  # every person present is an option
        assert all(o.lower().startswith(s.who) for o in s.options)  # all about the named person


def test_people_are_large_and_every_behaviour_slot_and_referent_appears():
    samples = _people(100)
    heights = [p["box"][3] - p["box"][1] for s in samples for p in s.info["people"]]
    assert min(heights) > 0.4  # each person covers a few vision patches top to bottom
    assert {s.label for s in samples} == set(synth.BEHAVIOURS)
    assert {s.referent for s in samples} == {"slot", "shirt"}
    assert {p["slot"] for s in samples for p in s.info["people"]} == set(synth.SLOTS)
    assert {len(s.info["people"]) for s in samples} == {2, 3}


def test_people_rows_are_intentions_rows(tmp_path):
    from edgevr.datasets import read_intentions

    counts = synth.write_dataset(tmp_path, 10, 0, size=(320, 180), people=True)
    assert sum(counts.values()) == 10
    recs = read_intentions(tmp_path / "train.jsonl").records
    assert recs and all(len(r.options) == 4 and 0 <= r.answer < 4 for r in recs)
    with pytest.raises(EdgevrError, match="pick one"):
        synth.write_dataset(tmp_path / "x", 10, 0, hard=True, people=True)
