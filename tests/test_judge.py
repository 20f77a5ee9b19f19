import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from edgevr.errors import EdgevrError
from edgevr.judge import JUDGE_PROMPT, OVERLAP_METRIC, HttpJudge, build_judge_prompt, overlap_score


def test_prompt_contains_both_texts_and_scale():
    p = build_judge_prompt("a man walks a dog", "  a woman rides a bike ")
    assert "a man walks a dog" in p and "a woman rides a bike" in p
    assert "Score: N" in p and "1 to 5" in p
    assert p.index("a woman rides a bike") < p.index("a man walks a dog")  # ground truth first
    assert "{prediction}" in JUDGE_PROMPT and "{reference}" in JUDGE_PROMPT


def test_overlap_score():
    assert overlap_score("A man walks a dog.", "a man walks a dog") == 1.0
    assert overlap_score("cats sleep", "a man walks a dog") == 0.0
    assert overlap_score("", "a man walks a dog") == 0.0
    partial = overlap_score("a man walks", "a man walks a dog")
    assert 0.0 < partial < 1.0
    assert partial == pytest.approx(2 * 1.0 * 0.6 / 1.6)  # LCS 3 of 3 and of 5 tokens
    # word order matters (LCS), unlike a bag of words
    assert overlap_score("dog a walks man a", "a man walks a dog") < 1.0
    assert "not the paper's metric" in OVERLAP_METRIC


class _Server:
    """A one-endpoint chat-completions server on 127.0.0.1 that answers with a fixed reply."""

    def __init__(self, reply: str, status: int = 200):
        self.requests = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                outer.requests.append({"path": self.path, "headers": dict(self.headers), "body": json.loads(body)})
                if status == 200:
                    data = json.dumps({"choices": [{"message": {"role": "assistant", "content": reply}}]}).encode()
                else:
                    data = reply.encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.timeout = 5
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=5)


def test_http_judge_round_trip():
    with _Server("Score: 4") as server:
        judge = HttpJudge(server.url, model="judge-model", api_key="sk-test", timeout=5)
        assert judge.score("a man walks a dog", "a man walks his dog") == 4
    req = server.requests[0]
    assert req["path"] == "/v1/chat/completions"
    assert req["headers"]["Authorization"] == "Bearer sk-test"
    assert req["body"]["model"] == "judge-model"
    assert req["body"]["temperature"] == 0
    user = req["body"]["messages"][-1]
    assert user["role"] == "user" and "a man walks his dog" in user["content"]


def test_http_judge_accepts_full_endpoint_and_unparseable_reply():
    with _Server("I cannot decide.") as server:
        judge = HttpJudge(server.url + "/v1/chat/completions", model="m", timeout=5)
        assert judge.score("x", "y") is None
    assert server.requests[0]["path"] == "/v1/chat/completions"
    assert "Authorization" not in server.requests[0]["headers"]


def test_http_judge_errors_are_edgevr_errors():
    with _Server('{"error": "model not found"}', status=404) as server:
        with pytest.raises(EdgevrError, match="HTTP 404.*model not found"):
            HttpJudge(server.url, model="m", timeout=5).score("x", "y")
    with pytest.raises(EdgevrError, match="cannot connect"):
        HttpJudge(server.url, model="m", timeout=2).score("x", "y")  # server is closed now

