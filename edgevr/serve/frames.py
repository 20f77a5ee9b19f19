"""Frames as resources: POST /v1/frames stores one decoded frame under an id (the client's `frame_id`, or one made
here), and a chat request or a stream question names it (`edgevr_frame://ID`, or `"edgevr": {"frame_id": ID}`)
instead of uploading and decoding the image again. Frames live in a FrameCache: least recently used first out,
bounded in bytes (a decoded frame counts width x height x 3); an unknown or evicted id is a 404.

An upload is the image itself (Content-Type image/png or image/jpeg, `?frame_id=...&timestamp=...` in the query)
or a JSON object {"image": "data:image/png;base64,...", "frame_id": ..., "timestamp": ...}."""

from __future__ import annotations

import json
import math
import time
import uuid
from dataclasses import dataclass

from PIL import Image

from edgevr.framecache import FrameCache
from edgevr.serve.protocol import ApiError, Limits, bad, check_frame_id, check_image, image_bytes, too_large

RAW_TYPES = ("image/png", "image/jpeg", "image/jpg", "application/octet-stream")


@dataclass(frozen=True)
class StoredFrame:
    id: str
    image: Image.Image  # decoded RGB, exactly as a chat request's image_url would be
    encoded_bytes: int
    timestamp: float | None
    created: int

    def describe(self) -> dict:
        return {"id": self.id, "object": "frame", "width": self.image.size[0], "height": self.image.size[1],
                "bytes": self.encoded_bytes, "timestamp": self.timestamp, "created": self.created}


def check_timestamp(ts, param: str = "timestamp") -> float | None:
    if ts is None:
        return None
    if isinstance(ts, str):
        try:
            ts = float(ts)
        except ValueError:
            ts = None
    if not isinstance(ts, (int, float)) or isinstance(ts, bool) or not math.isfinite(ts):
        raise bad("'timestamp' must be a finite number (seconds)", param, "invalid_timestamp")
    return float(ts)


def parse_upload(raw: bytes, content_type: str, query: dict, limits: Limits) -> tuple[bytes, str | None, float | None]:
    """(encoded image, frame_id or None, timestamp or None) of a POST /v1/frames body; 4xx for anything else."""
    kind = content_type.split(";")[0].strip().lower()
    if kind in RAW_TYPES:
        if len(raw) > limits.max_image_bytes:
            raise too_large(limits, None)
        if not raw:
            raise bad("the request body is empty: send the PNG or JPEG bytes", None, "missing_image")
        fid = query.get("frame_id")
        return raw, None if fid is None else check_frame_id(fid), check_timestamp(query.get("timestamp"))
    if kind not in ("application/json", ""):
        raise ApiError(415, f"unsupported Content-Type {kind!r}: send image/png, image/jpeg or application/json",
                       "invalid_request_error", None, "unsupported_media_type")
    try:
        body = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise bad("the request body is not valid JSON") from None
    if not isinstance(body, dict):
        raise bad("the request body must be a JSON object with 'image'")
    unknown = set(body) - {"image", "frame_id", "timestamp"}
    if unknown:
        raise bad(f"unknown field(s): {', '.join(sorted(unknown))}; use image, frame_id, timestamp", None)
    url = body.get("image")
    if not isinstance(url, str) or not url.strip():
        raise bad("'image' must be a data:image/png;base64,... URL", "image", "missing_image")
    data, _ = image_bytes(url, limits, "image")
    fid = body.get("frame_id")
    return data, None if fid is None else check_frame_id(fid), check_timestamp(body.get("timestamp"))


class FrameStore:
    def __init__(self, max_bytes: int):
        self.cache = FrameCache(max_bytes)

    def add(self, data: bytes, frame_id: str | None = None, timestamp: float | None = None) -> StoredFrame:
        """Decodes once and stores; the same frame_id again replaces the frame (413 when it cannot fit at all)."""
        image = check_image(data)
        frame = StoredFrame(frame_id or f"frame-{uuid.uuid4().hex}", image, len(data), timestamp, int(time.time()))
        w, h = image.size
        if not self.cache.put(frame.id, frame, w * h * 3):
            raise ApiError(413, f"a decoded {w}x{h} frame is larger than the frame store "
                           f"({self.cache.max_bytes} bytes, --frames-mb)", "invalid_request_error", None,
                           "frame_too_large")
        return frame

    def get(self, frame_id: str) -> StoredFrame:
        frame = self.cache.get(frame_id)
        if frame is None:
            raise ApiError(404, f"no frame {frame_id!r}: it was never uploaded, or it was evicted (POST /v1/frames "
                           "again)", "invalid_request_error", "frame_id", "frame_not_found")
        return frame

    def delete(self, frame_id: str) -> None:
        if not self.cache.discard(frame_id):
            raise ApiError(404, f"no frame {frame_id!r}", "invalid_request_error", "frame_id", "frame_not_found")
