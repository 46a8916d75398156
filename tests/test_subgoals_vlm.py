"""VLMJudge against a local OpenAI-compatible server started on 127.0.0.1 by the test."""

from __future__ import annotations

import base64
import json
import threading
import time
import zlib
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from echo_vla.envs.episodes import Episode, EpisodeWriter, SubgoalEvent, read_episodes
from echo_vla.subgoals import SubgoalTracker, VLMConfig, VLMJudge, encode_png, gate_episode, schema_errors
from echo_vla.subgoals.vlm import PLAN_SCHEMA, VERIFY_SCHEMA


class FakeVLM:
    """Serves /v1/chat/completions; ``mode`` picks the reply. Records every request body."""

    def __init__(self) -> None:
        self.mode = "valid"
        self.answer: dict = {}
        self.requests: list[dict] = []
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep test output clean
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                fake.requests.append({"path": self.path, "body": body, "auth": self.headers.get("Authorization")})
                if fake.mode == "http500":
                    self.send_response(500)
                    self.end_headers()
                    self.wfile.write(b"internal error")
                    return
                if fake.mode == "timeout":
                    time.sleep(0.6)
                content = {
                    "valid": lambda: json.dumps(fake.answer),
                    "timeout": lambda: json.dumps(fake.answer),
                    "malformed": lambda: '{"success": tru',
                    "schema": lambda: json.dumps({"success": "yes", "extra": 1}),
                }[fake.mode]()
                payload = json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
                    pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture()
def vlm():
    fake = FakeVLM()
    yield fake
    fake.close()


def _judge(fake: FakeVLM, retries: int = 2) -> VLMJudge:
    return VLMJudge(VLMConfig(base_url=fake.url, model="qwen2-vl-test", timeout=0.2, retries=retries, backoff=0.01))


def _episode(t: int = 8) -> Episode:
    rng = np.random.default_rng(0)
    return Episode(instruction="put the soup in the basket", task="libero:libero_object:0", suite="libero_object",
                   state=np.zeros((t, 8)), action=np.zeros((t, 7)), success=True,
                   images={"image": rng.integers(0, 255, (t, 16, 16, 3), dtype=np.uint8)},
                   events=[SubgoalEvent(3, "grasp the soup")], plan=["grasp the soup", "place it in the basket"],
                   episode_id="vlm-ep")


def test_png_encoder_round_trips_pixels():
    img = np.random.default_rng(1).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    png = encode_png(img)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    idat_len = int.from_bytes(png[33:37], "big")
    raw = zlib.decompress(png[41:41 + idat_len])
    rows = np.frombuffer(raw, np.uint8).reshape(5, 1 + 7 * 3)
    assert (rows[:, 0] == 0).all() and np.array_equal(rows[:, 1:].reshape(5, 7, 3), img)


def test_valid_answer_is_parsed_and_request_follows_the_openai_format(vlm, monkeypatch):
    monkeypatch.setenv("ECHO_VLA_VLM_API_KEY", "sk-test")
    judge = _judge(vlm)
    vlm.answer = {"success": True, "reason": "soup is in the basket"}
    assert judge.verify(_episode()) is True
    req = vlm.requests[-1]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sk-test"
    body = req["body"]
    assert body["model"] == "qwen2-vl-test"
    assert body["response_format"]["type"] == "json_schema"
    assert body["response_format"]["json_schema"]["schema"] == VERIFY_SCHEMA
    parts = body["messages"][-1]["content"]
    urls = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
    assert len(urls) == 3  # first frame, the sub-goal frame (3), last frame
    assert all(u.startswith("data:image/png;base64,") for u in urls)
    assert base64.b64decode(urls[0].split(",", 1)[1])[:4] == b"\x89PNG"
    assert judge.history[-1].ok and judge.history[-1].attempts == 1

    vlm.answer = {"subgoals": ["grasp the soup", "place it in the basket"]}
    assert judge.plan("put the soup in the basket", np.zeros((8, 8, 3), np.uint8)) == [
        "grasp the soup", "place it in the basket"]
    vlm.answer = {"success": False, "reason": "dropped"}
    assert judge.verify(_episode()) is False


@pytest.mark.parametrize("mode", ["malformed", "schema", "timeout", "http500"])
def test_every_failure_retries_then_means_not_verified_and_nothing_is_committed(vlm, tmp_path, mode):
    judge = _judge(vlm, retries=2)
    vlm.mode = mode
    vlm.answer = {"success": True}
    ep = _episode()
    assert gate_episode(judge, ep) is False  # no exception reaches the caller
    assert ep.verified is False
    assert len(vlm.requests) == 3, "one attempt plus two retries"
    rec = judge.history[-1]
    assert rec.kind == "verify" and not rec.ok and rec.attempts == 3 and rec.error
    # the same failures in the control loop: planning yields nothing, transitions are "not reached"
    assert judge.plan("put the soup in the basket") == []
    tracker = SubgoalTracker(judge, ["grasp the soup"], ordered=True)
    assert tracker.update(0, {"image": np.zeros((8, 8, 3), np.uint8), "instruction": "x"}) == []
    # memory building reads verified episodes only: the rejected episode never reaches it
    w = EpisodeWriter(tmp_path)
    w.write(ep)
    assert list(read_episodes(tmp_path, verified_only=True)) == []


def test_unreachable_server_and_missing_frames_are_not_verified():
    judge = VLMJudge(VLMConfig(base_url="http://127.0.0.1:9/v1", timeout=0.2, retries=1, backoff=0.01))
    assert judge.verify(_episode()) is False and judge.history[-1].attempts == 2
    ep = _episode()
    ep.images = {}
    assert judge.verify(ep) is False and "no 'image' frames" in judge.history[-1].error
    assert judge.transition([{"state": np.zeros(3)}], "grasp") is False


def test_schema_validator():
    assert schema_errors({"subgoals": ["a", "b"]}, PLAN_SCHEMA) == []
    assert schema_errors({"subgoals": []}, PLAN_SCHEMA)
    assert schema_errors({"subgoals": ["a", 3]}, PLAN_SCHEMA)
    assert schema_errors({"subgoals": ["a"], "x": 1}, PLAN_SCHEMA)
    assert schema_errors({"success": 1}, VERIFY_SCHEMA)  # an int is not a boolean
    assert schema_errors({"success": True}, VERIFY_SCHEMA) == []
    assert schema_errors([], VERIFY_SCHEMA)
