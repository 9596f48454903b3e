"""Joint instructions of the pseudo long-horizon pairs from a user's own LLM, as the paper builds them.

`gondola-rt data build --instruction-llm URL` asks an OpenAI-compatible chat-completions endpoint
(a local llama.cpp / vLLM / Ollama server, or a hosted one; nothing is downloaded) to merge the two
instructions of each pair into one. Without it the joint instruction comes from the template
grammar in `long_horizon`. An LLM does not answer the same twice, so every answer is kept in the
dataset folder (`JOIN_CACHE`, keyed by the two episodes and the pair's template): a resumed or
repeated build reads it back and asks again only for new pairs, and the dataset stays reproducible
from its folder. A failed call, or an answer that is not one plausible instruction, stops the build
with a message naming the endpoint; it never falls back silently to the templates.
"""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from gondola_rt.errors import DataError

JOIN_CACHE = "long_horizon_instructions.json"
API_KEY_ENV = "GONDOLA_LLM_API_KEY"  # sent as a bearer token when set
MAX_CHARS = 300

PROMPT = ("Combine these two robot manipulation instructions into one natural instruction that asks for the "
          "first task and then the second, keeping every object and colour name exactly as written. Answer with "
          "the combined instruction only, on one line.\nFirst: {a}\nSecond: {b}")


class LlmJoinError(DataError, RuntimeError):
    """The instruction endpoint failed or gave an answer that is not one instruction."""


@dataclass(frozen=True)
class LlmJoiner:
    url: str  # the endpoint's base (…/v1) or its full …/chat/completions address
    model: str = "default"
    timeout_s: float = 60.0

    @property
    def endpoint(self) -> str:
        u = self.url.rstrip("/")
        return u if u.endswith("/chat/completions") else f"{u}/chat/completions"

    def join(self, a: str, b: str) -> str:
        body = json.dumps({"model": self.model, "temperature": 0,
                           "messages": [{"role": "user", "content": PROMPT.format(a=a.strip(), b=b.strip())}]})
        headers = {"Content-Type": "application/json"}
        if os.environ.get(API_KEY_ENV):
            headers["Authorization"] = f"Bearer {os.environ[API_KEY_ENV]}"
        req = urllib.request.Request(self.endpoint, body.encode(), headers, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                reply = json.loads(r.read().decode("utf-8"))
        except urllib.error.HTTPError as e:
            raise LlmJoinError(f"--instruction-llm {self.endpoint}: HTTP {e.code} {e.reason}") from None
        except (urllib.error.URLError, OSError) as e:
            raise LlmJoinError(f"--instruction-llm {self.endpoint}: cannot reach it ({e})") from None
        except ValueError:
            raise LlmJoinError(f"--instruction-llm {self.endpoint}: the answer is not JSON") from None
        try:
            text = reply["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise LlmJoinError(f"--instruction-llm {self.endpoint}: no choices[0].message.content in the answer "
                               "(expected an OpenAI-compatible chat completion)") from None
        return check_instruction(text, self.endpoint)


def check_instruction(text: object, source: str) -> str:
    """One line of plausible instruction text, stripped of quotes; else LlmJoinError."""
    if not isinstance(text, str):
        raise LlmJoinError(f"{source}: the instruction is {type(text).__name__}, not text")
    line = text.strip().strip('"').strip()
    if not line or "\n" in line or len(line) > MAX_CHARS:
        raise LlmJoinError(f"{source}: expected one instruction of 1..{MAX_CHARS} characters on one line, got "
                           f"{text[:80]!r}{'...' if len(text) > 80 else ''}")
    return line


class JoinCache:
    """The answers kept in the dataset folder: {"<rel a>|<rel b>|<template>": instruction}."""

    def __init__(self, root: str | Path) -> None:
        self.path = Path(root) / JOIN_CACHE
        self.answers: dict[str, str] = {}
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text(encoding="utf-8"))
            except ValueError:
                raise LlmJoinError(f"{self.path}: not JSON; delete it to ask the LLM again") from None
            if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
                raise LlmJoinError(f"{self.path}: expected an object of instruction strings")
            self.answers = {k: check_instruction(v, str(self.path)) for k, v in data.items()}

    @staticmethod
    def key(rel_a: str, rel_b: str, template: int) -> str:
        return f"{rel_a}|{rel_b}|{template}"

    def get_or_ask(self, joiner: LlmJoiner, rel_a: str, rel_b: str, template: int, a: str, b: str) -> str:
        k = self.key(rel_a, rel_b, template)
        if k not in self.answers:
            self.answers[k] = joiner.join(a, b)
            self._save()  # each answer kept as it comes: an interrupted build asks no question twice
        return self.answers[k]

    def _save(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps(self.answers, indent=1, sort_keys=True), encoding="utf-8")
        tmp.replace(self.path)
