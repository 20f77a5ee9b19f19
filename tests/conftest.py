import contextlib
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PIL import Image  # noqa: E402

TINY = ["tiny-qwen2.5-vl", "tiny-gemma3", "tiny-llava-ov-1.5"]


def random_image(seed: int = 0, size=(120, 90)) -> Image.Image:
    rng = np.random.RandomState(seed)
    return Image.fromarray(rng.randint(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def png(img) -> bytes:
    import io

    buf = io.BytesIO()
    img.save(buf, "PNG")
    return buf.getvalue()


def data_url(img) -> str:
    import base64

    return "data:image/png;base64," + base64.b64encode(png(img)).decode()


def tiny_backbone(name: str):
    """A fresh tiny backbone (cheap: well under a second); tests that add LoRA or hooks get their own."""
    from edgevr.backbones import load_backbone

    return load_backbone(name)


def lora_backbone(name: str, scale: float = 0.2):
    """A fresh tiny backbone with a LoRA adapter whose B matrices are random (a zero B would change nothing)."""
    import torch

    bb = tiny_backbone(name)
    bb.add_lora()
    with torch.no_grad():
        for n, p in bb.model.named_parameters():
            if "lora_B" in n:
                p.normal_(0, scale)
    return bb


@pytest.fixture(params=TINY)
def tiny_name(request):
    return request.param


@contextlib.contextmanager
def serving(session, cfg=None, key: str = "x"):
    """A real server for `session` (or a dict of them) on 127.0.0.1, a free port, with an openai client for it as
    `.client`; the sessions are closed on the way out."""
    import openai

    from edgevr.serve.app import ServeConfig, ServerThread, build_app

    try:
        with ServerThread(build_app(cfg or ServeConfig(), session=session)) as srv:
            srv.session = session
            srv.client = openai.OpenAI(base_url=srv.url + "/v1", api_key=key, max_retries=0, timeout=120)
            yield srv
    finally:
        for s in session.values() if isinstance(session, dict) else [session]:
            s.close()
