"""The ``openai`` narrator: a VLM behind any OpenAI-compatible chat-completions server.

vLLM, Ollama, llama.cpp's server and LM Studio all take the frame as a base64 data URL content
part. The API key comes from an environment variable only (named by ``api_key_env``); it goes out
as the Authorization header and is never stored, nor shown: server text relayed to the user has
it redacted. Retries with exponential backoff cover timeouts, lost connections, 429, 5xx and a
success status whose body is not a chat completion; other refusals fail the sample, and an
unusable key or model stops the run, since no sample could succeed.
"""
from __future__ import annotations

import base64
import hashlib
import os
import random
import string
import time
from pathlib import Path
from typing import Any

import numpy as np

from n2n.narration.plugins import NarrationFailed
from n2n.narration.overlay import HORIZON_S, Frame, overlay_jpeg
from n2n.errors import UserError
from n2n.registry import cards_dir, register

FATAL_STATUS = (401, 403, 404)     # the key or the model is wrong: every sample would fail
PLACEHOLDERS = ("seconds", "waypoints", "final")


def prompt_path(name: str | Path) -> Path:
    """A prompt file: a path as given, or a name found next to the narrator cards."""
    p = Path(os.path.expanduser(str(name)))
    if p.is_file():
        return p
    in_registry = cards_dir() / "narrator" / str(name)
    if in_registry.is_file():
        return in_registry
    shipped = sorted(f.name for f in (cards_dir() / "narrator").glob("*.txt"))
    raise UserError(f"prompt file {name} not found (give a path, or one of: {', '.join(shipped) or 'none'})")


def load_prompt(name: str | Path) -> string.Template:
    """The prompt template; it may use $seconds, $waypoints and $final, and nothing else."""
    path = prompt_path(name)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read the prompt ({exc})") from None
    tpl = string.Template(text)
    try:
        tpl.substitute({k: "" for k in PLACEHOLDERS})
    except KeyError as exc:
        raise UserError(f"{path}: unknown placeholder ${exc.args[0]}; valid: "
                        f"{', '.join('$' + k for k in PLACEHOLDERS)} (write $$ for a dollar sign)") from None
    except ValueError as exc:
        raise UserError(f"{path}: bad placeholder ({exc}); write $$ for a dollar sign") from None
    if not text.strip():
        raise UserError(f"{path}: the prompt is empty")
    return tpl


def _xy(p: np.ndarray) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f})"


def prompt_text(tpl: string.Template, frame: Frame) -> str:
    wps = frame.waypoints
    return tpl.substitute(seconds=f"{HORIZON_S:g}",
                          waypoints=", ".join(_xy(p) for p in wps) if len(wps) else "none (the trajectory ends)",
                          final=_xy(wps[-1]) if len(wps) else "(0.0, 0.0)")


@register("narrator", "openai")
class OpenAINarrator:
    """Narrations from a VLM speaking the OpenAI chat-completions API."""

    signature: str  # names its output: the model and the prompt's hash

    def __init__(self, base_url: str = "http://127.0.0.1:8000/v1", model: str = "Qwen/Qwen2-VL-72B-Instruct",
                 api_key_env: str = "OPENAI_API_KEY",
                 prompt: str = "social_llava.prompt.txt", timeout: float = 60.0, retries: int = 4,
                 backoff: float = 1.0, max_backoff: float = 30.0, max_tokens: int = 120,
                 temperature: float = 0.2, image_width: int = 480):
        try:
            import openai
        except ImportError:
            raise UserError("the openai narrator needs the openai package: pip install 'n2n[vlm]'") from None
        if not str(base_url).startswith(("http://", "https://")):
            raise UserError(f"narrator openai: base_url must start with http:// or https://, got {base_url!r}")
        for name, value in (("timeout", timeout), ("max_tokens", max_tokens), ("image_width", image_width)):
            if not value > 0:
                raise UserError(f"narrator openai: {name} must be positive, got {value}")
        if retries < 0 or backoff < 0:
            raise UserError(f"narrator openai: retries and backoff must be >= 0, got {retries}, {backoff}")
        self._openai = openai
        self.model, self.base_url = str(model), str(base_url)
        self.template = load_prompt(prompt)
        self.retries, self.backoff, self.max_backoff = int(retries), float(backoff), float(max_backoff)
        self.max_tokens, self.temperature, self.image_width = int(max_tokens), float(temperature), int(image_width)
        sha = hashlib.sha256(self.template.template.encode()).hexdigest()[:10]
        self.signature = f"openai:{self.model}:prompt-{sha}"
        # local servers take any key; the client insists on one, so send a harmless placeholder
        key = os.environ.get(api_key_env, "").strip() or "EMPTY"
        self._secret = key if key != "EMPTY" else ""  # redacted from every server text relayed
        # n2n retries itself (its own backoff, counted attempts), so the client must not
        self._client = openai.OpenAI(base_url=self.base_url, api_key=key, timeout=float(timeout), max_retries=0)

    def messages(self, frame: Frame) -> list[dict[str, Any]]:
        url = "data:image/jpeg;base64," + base64.b64encode(overlay_jpeg(frame, self.image_width)).decode()
        return [{"role": "user", "content": [
            {"type": "text", "text": prompt_text(self.template, frame)},
            {"type": "image_url", "image_url": {"url": url}}]}]

    def narrate(self, frame: Frame) -> dict[str, Any]:
        oa = self._openai
        messages = self.messages(frame)
        last = ""
        for attempt in range(self.retries + 1):
            if attempt:
                delay = min(self.max_backoff, self.backoff * 2 ** (attempt - 1))
                time.sleep(delay * (0.5 + random.random() / 2))   # jitter: clients do not retry in lockstep
            try:
                reply = self._client.chat.completions.create(
                    model=self.model, messages=messages, max_tokens=self.max_tokens,
                    temperature=self.temperature)
            except (oa.APITimeoutError, oa.APIConnectionError) as exc:
                last = self.relay(f"{type(exc).__name__}: {exc}")
                continue
            except oa.APIStatusError as exc:
                if exc.status_code in FATAL_STATUS:
                    raise UserError(f"{self.base_url}: the server refused the request with "
                                    f"{exc.status_code} ({self.relay(exc)}); check --model {self.model} "
                                    f"and the API key variable") from None
                last = f"HTTP {exc.status_code}: {self.relay(exc)}"
                if exc.status_code == 429 or exc.status_code >= 500:
                    continue
                raise NarrationFailed(last, attempt + 1) from None
            except ValueError as exc:  # json.JSONDecodeError: a success status whose body does not parse
                last = self.relay(f"the server answered with a body that is not JSON: {getattr(exc, 'doc', exc)}")
                continue  # a proxy's error page or a half-written reply: transient, like a 5xx
            try:
                text = reply_text(reply)
            except BadReply as exc:
                last = self.relay(f"the server answered with {exc}")
                continue
            if not text:
                last = "the server returned an empty narration"
                continue
            return {"text": " ".join(text.split()), "model": self.model}
        raise NarrationFailed(last, self.retries + 1)

    def relay(self, said: Any) -> str:
        """Server text as shown to the user: the API key replaced wherever it appears (before
        shortening, so no part of it survives a cut), then cut to one short line."""
        text = str(getattr(said, "message", "") or said)
        return _short(text.replace(self._secret, "[API key redacted]") if self._secret else text)


class BadReply(Exception):
    """A reply that parsed but is not a chat completion."""


def reply_text(reply: Any) -> str:
    """The narration a chat-completion reply holds ("" when it has none); BadReply, saying what
    came instead, when it is not one (the client hands back a str for a non-JSON content type)."""
    if isinstance(reply, (str, bytes)):
        body = reply.decode(errors="replace") if isinstance(reply, bytes) else reply
        raise BadReply(f"a body that is not JSON: {body}")
    choices = getattr(reply, "choices", None)
    if choices is None or not isinstance(choices, list):
        raise BadReply(f"JSON that is not a chat completion: {_body(reply)}")
    if not choices:
        return ""
    content = getattr(getattr(choices[0], "message", None), "content", None)
    if content is not None and not isinstance(content, str):
        raise BadReply(f"a chat completion whose message is not text: {_body(reply)}")
    return (content or "").strip()


def _body(reply: Any) -> str:
    dump = getattr(reply, "model_dump_json", None)
    return dump(exclude_none=True) if callable(dump) else repr(reply)


def _short(text: str) -> str:
    msg = " ".join(text.split())
    return msg if len(msg) <= 200 else msg[:197] + "..."

