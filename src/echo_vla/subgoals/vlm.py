"""A VLM planner/judge behind any OpenAI-compatible ``/v1/chat/completions`` server (vLLM, Ollama, SGLang,
llama.cpp serving e.g. Qwen2-VL-7B-Instruct, the paper's judge, App. D.1).

Images go as base64 PNG data URLs; answers are constrained with ``response_format`` JSON schemas and
re-validated here. Standard library only (urllib, zlib). Every failure (connection, timeout, HTTP error,
malformed JSON, schema violation) is retried and then reported as "no sub-goals" / "not reached" /
"not verified": nothing raises into the control loop, and an unverified episode never reaches memory.
"""

from __future__ import annotations

import base64
import json
import os
import struct
import time
import urllib.error
import urllib.request
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from echo_vla.envs.episodes import Episode

from .base import Frame

PLAN_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {"subgoals": {"type": "array", "items": {"type": "string", "minLength": 1},
                                "minItems": 1, "maxItems": 12}},
    "required": ["subgoals"],
    "additionalProperties": False,
}
TRANSITION_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {"reached": {"type": "boolean"}, "reason": {"type": "string"}},
    "required": ["reached"],
    "additionalProperties": False,
}
VERIFY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {"success": {"type": "boolean"}, "reason": {"type": "string"}},
    "required": ["success"],
    "additionalProperties": False,
}

SYSTEM_PROMPT = (
    "You are a strict judge of robot manipulation videos. Answer only with JSON matching the schema. "
    "When unsure, answer that the sub-goal is not reached or the task did not succeed."
)


def encode_png(image: np.ndarray) -> bytes:
    """Encode an ``[H, W, 3]`` uint8 frame as PNG (no filter, zlib level 6)."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected a uint8 [H, W, 3] image, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def image_data_url(image: np.ndarray) -> str:
    return "data:image/png;base64," + base64.b64encode(encode_png(image)).decode("ascii")


_TYPES: dict[str, tuple[type, ...]] = {"object": (dict,), "array": (list,), "string": (str,), "boolean": (bool,),
                                       "integer": (int,), "number": (int, float), "null": (type(None),)}


def schema_errors(value: Any, schema: dict[str, Any], path: str = "$") -> list[str]:
    """Violations of a JSON-schema subset (type, properties, required, additionalProperties, items,
    minItems, maxItems, minLength, enum); empty when ``value`` conforms."""
    errs: list[str] = []
    typ = schema.get("type")
    if typ is not None:
        ok = isinstance(value, _TYPES[typ]) and not (typ in ("integer", "number") and isinstance(value, bool))
        if not ok:
            return [f"{path}: expected {typ}, got {type(value).__name__}"]
    if "enum" in schema and value not in schema["enum"]:
        errs.append(f"{path}: {value!r} not in {schema['enum']}")
    if isinstance(value, dict):
        props = schema.get("properties", {})
        errs += [f"{path}: missing {k!r}" for k in schema.get("required", []) if k not in value]
        if schema.get("additionalProperties") is False:
            errs += [f"{path}: unexpected {k!r}" for k in value if k not in props]
        for k, sub in props.items():
            if k in value:
                errs += schema_errors(value[k], sub, f"{path}.{k}")
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0):
            errs.append(f"{path}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            errs.append(f"{path}: more than {schema['maxItems']} items")
        if "items" in schema:
            for i, item in enumerate(value):
                errs += schema_errors(item, schema["items"], f"{path}[{i}]")
    if isinstance(value, str) and len(value) < schema.get("minLength", 0):
        errs.append(f"{path}: shorter than {schema['minLength']}")
    return errs


@dataclass
class VLMConfig:
    """Server and call settings. ``base_url`` includes the ``/v1`` prefix. The API key, when needed, is
    read from the environment variable named by ``api_key_env``."""

    base_url: str = "http://127.0.0.1:8000/v1"
    model: str = "Qwen/Qwen2-VL-7B-Instruct"
    api_key_env: str = "ECHO_VLA_VLM_API_KEY"
    timeout: float = 30.0  # seconds per request
    retries: int = 2  # extra attempts after the first
    backoff: float = 0.5  # seconds, doubled per retry
    max_tokens: int = 256
    temperature: float = 0.0
    max_images: int = 6  # key frames sent to verify()
    image_key: str = "image"


@dataclass
class CallRecord:
    """One logical judge call (after retries)."""

    kind: str
    attempts: int
    ok: bool
    error: str = ""


@dataclass
class VLMJudge:
    """OpenAI-compatible VLM planner and judge."""

    config: VLMConfig = field(default_factory=VLMConfig)
    name: str = "vlm"
    ordered: bool = True  # its plan is an ordered list of sub-goals
    history: list[CallRecord] = field(default_factory=list)

    # -- transport -----------------------------------------------------------------------------------
    def _post(self, body: dict[str, Any]) -> dict[str, Any]:
        url = self.config.base_url.rstrip("/") + "/chat/completions"
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.config.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        req = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
        with urllib.request.urlopen(req, timeout=self.config.timeout) as resp:  # noqa: S310 - user-configured URL
            return json.loads(resp.read().decode("utf-8"))

    def ask(self, kind: str, text: str, images: Sequence[np.ndarray], schema: dict[str, Any]) -> dict[str, Any] | None:
        """One schema-constrained question; the parsed, validated answer or None after all retries."""
        content: list[dict[str, Any]] = [{"type": "text", "text": text}]
        try:
            content += [{"type": "image_url", "image_url": {"url": image_data_url(im)}} for im in images]
        except Exception as exc:  # noqa: BLE001 - a bad frame is a failed call, not a crash
            self.history.append(CallRecord(kind, 0, False, f"image: {exc}"))
            return None
        body = {
            "model": self.config.model,
            "messages": [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": content}],
            "temperature": self.config.temperature,
            "max_tokens": self.config.max_tokens,
            "response_format": {"type": "json_schema",
                                "json_schema": {"name": f"echo_{kind}", "schema": schema, "strict": True}},
        }
        error = ""
        attempts = 0
        for attempt in range(self.config.retries + 1):
            attempts = attempt + 1
            if attempt:
                time.sleep(self.config.backoff * 2 ** (attempt - 1))
            try:
                reply = self._post(body)
                text_out = reply["choices"][0]["message"]["content"]
                if not isinstance(text_out, str):
                    raise ValueError("message content is not a string")
                answer = json.loads(text_out)
                errs = schema_errors(answer, schema)
                if errs:
                    raise ValueError("schema violation: " + "; ".join(errs[:3]))
                self.history.append(CallRecord(kind, attempts, True))
                return answer
            except urllib.error.HTTPError as exc:
                error = f"HTTP {exc.code}"
            except Exception as exc:  # noqa: BLE001 - timeouts, refused connections, bad JSON, bad shape
                error = f"{type(exc).__name__}: {exc}"
        self.history.append(CallRecord(kind, attempts, False, error))
        return None

    # -- the judge protocol --------------------------------------------------------------------------
    def plan(self, instruction: str, image: np.ndarray | None = None) -> list[str]:
        text = (f"Task: {instruction!r}. Decompose it into the ordered, visually verifiable sub-goals a "
                "robot arm must reach (short imperative phrases).")
        ans = self.ask("plan", text, [] if image is None else [image], PLAN_SCHEMA)
        return [s.strip() for s in ans["subgoals"]] if ans else []

    def transition(self, frames: Sequence[Frame], subgoal: str) -> bool:
        images = [f[self.config.image_key] for f in frames[-2:] if self.config.image_key in f]
        if not images:
            return False
        instruction = frames[-1].get("instruction", "")
        text = (f"Task: {instruction!r}. Sub-goal: {subgoal!r}. The last image is the current camera frame"
                + (", the one before it an earlier frame" if len(images) > 1 else "")
                + ". Has the sub-goal been reached in the current frame?")
        ans = self.ask("transition", text, images, TRANSITION_SCHEMA)
        return bool(ans and ans["reached"] is True)

    def key_frames(self, episode: Episode) -> list[int]:
        """First frame, sub-goal transition frames, last frame, at most ``max_images``."""
        t = episode.num_steps
        idx = sorted({0, t - 1, *[e.step for e in episode.events]})
        if len(idx) > self.config.max_images:
            keep = np.linspace(0, len(idx) - 1, self.config.max_images).round().astype(int)
            idx = [idx[i] for i in keep]
        return idx

    def verify(self, episode: Episode) -> bool:
        images = episode.images.get(self.config.image_key)
        if images is None or episode.num_steps == 0:
            self.history.append(CallRecord("verify", 0, False, f"episode has no {self.config.image_key!r} frames"))
            return False
        idx = self.key_frames(episode)
        goals = ", ".join(repr(s) for s in episode.plan) or "(none given)"
        text = (f"Task: {episode.instruction!r}. Planned sub-goals: {goals}. The images are key frames of one "
                f"attempt in time order (steps {idx}). Did the robot complete the whole task, with the sub-goals "
                "in a consistent order?")
        ans = self.ask("verify", text, [images[i] for i in idx], VERIFY_SCHEMA)
        return bool(ans and ans["success"] is True)
