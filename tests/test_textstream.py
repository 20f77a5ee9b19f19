"""Streaming text is decoded incrementally (one DecodeStream step per token) and its pieces concatenate to the
answer's text, decode(tokens): exactly for text, as a prefix for any tokens: multi-byte characters split across tokens, special tokens,
whitespace at either end."""

from conftest import tiny_backbone
from hypothesis import given, settings
from hypothesis import strategies as st

BB = tiny_backbone("tiny-qwen2.5-vl")
TEXTS = ["  héllo wörld  ", "\n\nok", "a  b\t", "日本語 ✓", " ", "<|im_end|>x <|im_end|>"]


def _pieces(stream, tokens):
    return [stream.step(t) for t in tokens]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(0, len(BB.tokenizer) - 1), max_size=40))
def test_pieces_are_always_a_prefix_of_the_answer_for_any_tokens(tokens):
    # bytes that never complete a character stay held (the session sends the answer's rest when it ends)
    answer, sent = BB.decode(tokens), ""
    for piece in _pieces(BB.decode_stream(), tokens):
        sent += piece
        assert answer.startswith(sent)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.sampled_from(TEXTS), min_size=1, max_size=5))
def test_pieces_of_real_text_concatenate_and_arrive_as_they_complete(parts):
    tokens = BB.tokenizer.encode("".join(parts), add_special_tokens=False)
    pieces = _pieces(BB.decode_stream(), tokens)
    assert "".join(pieces) == BB.decode(tokens)
    assert "\ufffd" not in "".join(pieces)  # an incomplete character is held back, never sent broken
    for k in range(len(tokens) + 1):  # each prefix's pieces are a prefix of the full answer
        assert BB.decode(tokens).startswith("".join(pieces[:k]))


def test_the_deploy_text_streams_like_the_torch_text():
    from edgevr.deploy.text import Text
    from edgevr.presets import shipped_dir

    art = shipped_dir("mini-social") / "onnx-int8"
    import json

    m = json.loads((art / "manifest.json").read_text())
    text = Text((art / m["files"]["tokenizer"]).read_text(), (art / m["files"]["chat_template"]).read_text(),
                m["sequence"])
    ids = text.tok.encode(" the person wants help  ").ids
    assert "".join(_pieces(text.decode_stream(), ids)) == text.decode(ids) == "the person wants help"
