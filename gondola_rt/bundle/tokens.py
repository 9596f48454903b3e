"""The tokenizer file against the manifest's special tokens, read as JSON (no `tokenizers`, no
session): each token the manifest names must have the manifest's id in the tokenizer."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gondola_rt.bundle.schema import MANIFEST, BundleError, Manifest


def _token_ids(tok: Any, path: Path) -> dict[str, int]:
    """content -> id as `tokenizers` resolves it: the model's vocabulary, overridden by added_tokens."""
    if not isinstance(tok, dict):
        raise BundleError(f"{path}: expected a `tokenizers` JSON object, got {type(tok).__name__}")
    ids: dict[str, int] = {}
    vocab = tok.get("model", {}).get("vocab") if isinstance(tok.get("model"), dict) else None
    if isinstance(vocab, dict):
        ids.update({k: v for k, v in vocab.items() if isinstance(k, str) and isinstance(v, int)})
    elif isinstance(vocab, list):  # Unigram: [piece, score] by id
        ids.update({e[0]: i for i, e in enumerate(vocab) if isinstance(e, list) and e and isinstance(e[0], str)})
    added = tok.get("added_tokens", [])
    if not isinstance(added, list):
        raise BundleError(f"{path}: added_tokens: expected an array, got {type(added).__name__}")
    for i, a in enumerate(added):
        if not (isinstance(a, dict) and isinstance(a.get("content"), str) and isinstance(a.get("id"), int)):
            raise BundleError(f"{path}: added_tokens[{i}]: expected an object with a string content and an integer id")
        ids[a["content"]] = a["id"]
    return ids


def check_special_tokens(root: Path, m: Manifest) -> None:
    """Each manifest special token has its manifest id in the tokenizer file (after the hash check)."""
    path = root / m.tokenizer.file
    try:
        tok = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{path}: not a `tokenizers` tokenizer file ({e})") from None
    ids = _token_ids(tok, path)
    for t, want in m.special_tokens.items():
        got = ids.get(t)
        if got != want:
            has = "is missing from the tokenizer" if got is None else f"has id {got} in the tokenizer"
            raise BundleError(f"{path}: token {t!r} {has}, {want} in {MANIFEST} special_tokens (export the "
                              "tokenizer and the manifest together)")
