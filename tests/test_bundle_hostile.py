"""Hostile and damaged bundles against `load_bundle`: every case is a BundleError naming the file
(and for the manifest the field) before any onnxruntime session is created, and no file outside
the bundle directory is opened. The cases are generated: each file truncated, bit-flipped and
swapped; each manifest field (walked from the manifest's own JSON) deleted, retyped and set to
absurd values; paths that escape the bundle; tokenizer and hash damage. Counts go to
results/reliability/ for docs/reliability.md."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import onnxruntime as ort
import pytest

import synthetic_bundle as sb
from gondola_rt import errors
from gondola_rt.bundle import load_bundle, parse_manifest
from gondola_rt.planner.cpu_kernels import rewrite  # noqa: F401  (imported before the audit starts)
from reliability_record import record


class SessionCreated(BaseException):  # not an Exception: load_bundle must not wrap it
    """load_bundle got past every check to onnxruntime."""


_OPENED: list[str] = []
_AUDIT = {"on": False}


def _audit(event: str, args: tuple) -> None:
    if _AUDIT["on"] and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)
# a lazy import reads the package's own code, and the memory check the kernel's figures (/proc,
# the cgroup's files under /sys); anything else outside the bundle is a failure
_CODE = [Path(errors.__file__).resolve().parent, Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve(),
         Path("/proc"), Path("/sys/fs/cgroup")]


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("hostile")
    sb.build(base / "pristine")
    outside = base / "outside"
    outside.mkdir()
    for f in (base / "pristine").iterdir():  # byte-identical copies: a symlink to them passes any hash
        shutil.copy(f, outside / f.name)
    return base / "pristine"


def _attempt(root: Path, monkeypatch) -> tuple[str, str]:
    """(outcome, message): "error" (a BundleError before any session), "accepted" (checks passed),
    or "other" (any other exception, with its type); reads outside root fail the test."""
    def refuse(*a, **k):
        raise SessionCreated

    monkeypatch.setattr(ort, "InferenceSession", refuse)
    _OPENED.clear()
    _AUDIT["on"] = True
    try:
        load_bundle(root, num_threads=1)
        outcome, msg = "accepted", ""  # unreachable while InferenceSession refuses
    except SessionCreated:
        outcome, msg = "accepted", ""
    except errors.BundleError as e:
        outcome, msg = "error", str(e)
    except BaseException as e:  # noqa: BLE001 - the contract is about every other type
        outcome, msg = "other", f"{type(e).__name__}: {e}"
    finally:
        _AUDIT["on"] = False
    real = root.resolve()
    outside = [p for p in map(lambda q: Path(q).resolve(), _OPENED)
               if not p.is_relative_to(real) and not any(p.is_relative_to(c) for c in _CODE)]
    assert not outside, f"read outside the bundle {root}: {outside}"
    return outcome, msg


def _fresh(pristine: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(pristine, dst, symlinks=True)
    return dst


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def _write(root: Path, m: Any) -> None:
    (root / "manifest.json").write_text(json.dumps(m, indent=1))


# ----------------------------------------------------------------------------------------------
# files: truncated, bit-flipped, swapped

def _flip_positions(n: int, seed: int) -> list[int]:
    r = np.random.default_rng(seed)
    return sorted({0, n // 2, n - 1, *map(int, r.integers(0, n, 5))})


def _file_cases(pristine: Path) -> Iterator[tuple[str, str, Callable[[Path], None]]]:
    files = sorted(p.name for p in pristine.iterdir())
    for name in files:
        n = (pristine / name).stat().st_size
        for keep in (0, 1, n // 2, n - 1):
            def trunc(root, name=name, keep=keep):
                with open(root / name, "r+b") as f:
                    f.truncate(keep)
            yield "truncated", f"{name}[:{keep}]", trunc
        for pos in _flip_positions(n, seed=n):
            for bit in (0, 7):
                def flip(root, name=name, pos=pos, bit=bit):
                    b = bytearray((root / name).read_bytes())
                    b[pos] ^= 1 << bit
                    (root / name).write_bytes(bytes(b))
                yield "bit-flipped", f"{name}@{pos}^{1 << bit}", flip
    for i, a in enumerate(files):
        for b in files[i + 1:]:
            def swap(root, a=a, b=b):
                ta, tb = (root / a).read_bytes(), (root / b).read_bytes()
                (root / a).write_bytes(tb)
                (root / b).write_bytes(ta)
            yield "swapped", f"{a}<->{b}", swap
    for name in files:
        yield "removed", name, lambda root, name=name: (root / name).unlink()
        def to_dir(root, name=name):
            (root / name).unlink()
            (root / name).mkdir()
        yield "a directory", name, to_dir


# manifest fields whose value is free text or free-form: any value of the right type is a valid bundle
FREE = ("created_by", "source", "chat_template.name", "chat_template.system", "chat_template.suffix",
        "chat_template.stop_words", "chat_template.instruction", "actions", "vision.mean", "sam2.mean",
        # positive numbers without an upper bound in the format: a huge std or view limit is odd, not unsafe
        "vision.std", "sam2.std", "vision.max_llm_views")


def _is_free(path: str) -> bool:
    return any(path == f or path.startswith(f + ".") or path.startswith(f + "[") for f in FREE)


def _manifest_bitflip_ok(orig: dict, root: Path) -> bool:
    """A bit flip that still parses changed only free-text fields (the manifest has no checksum of itself)."""
    try:
        new = json.loads((root / "manifest.json").read_text())
    except Exception:  # noqa: BLE001
        return False
    a, b = parse_manifest(orig), parse_manifest(new)
    strict = ("format", "format_version", "quant", "graphs", "tokenizer", "special_tokens", "stop_token_ids", "llm",
              "parity")
    return all(getattr(a, k) == getattr(b, k) for k in strict)


def test_damaged_files_are_bundle_errors(pristine, tmp_path, monkeypatch):
    orig = _manifest(pristine)
    counts: dict[str, int] = {}
    bad, accepted_flips, unread = [], [], []
    for kind, name, apply in _file_cases(pristine):
        root = _fresh(pristine, tmp_path / "b")
        apply(root)
        outcome, msg = _attempt(root, monkeypatch)
        counts[kind] = counts.get(kind, 0) + 1
        target = name.split("[")[0].split("@")[0].split("<->")[0]
        if outcome == "accepted" and kind == "bit-flipped" and target == "manifest.json" and _manifest_bitflip_ok(orig, root):
            accepted_flips.append(name)
        elif outcome == "accepted" and target == "parity.json" and kind in ("truncated", "bit-flipped"):
            unread.append(name)  # the export's parity report: listed, never read by the runtime, not hashed
        elif outcome != "error" or str(root) not in msg:
            bad.append((kind, name, outcome, msg[:300]))
    total = sum(counts.values())
    record("bundle_files", tried="each file of the synthetic bundle truncated (4 lengths), bit-flipped (bits 0 "
           "and 7 at up to 8 positions), swapped with every other, removed, replaced by a directory", cases=total,
           outcome=f"BundleError naming the file before any session in "
           f"{total - len(accepted_flips) - len(unread) - len(bad)}; {len(accepted_flips)} manifest bit flips inside "
           f"free-text values load (the manifest has no checksum of itself); {len(unread)} changes to parity.json "
           "load (the export's report: not hashed, never read by the runtime)",
           failures=len(bad), by_kind=counts)
    assert not bad, f"{len(bad)} of {total} cases: {bad[:10]}"


# ----------------------------------------------------------------------------------------------
# manifest fields: walked from the manifest itself

WRONG_TYPES: list[Any] = [None, True, 1.5, "s", [], {}, 7]
ABSURD: list[Any] = [-1, 0, 2 ** 63, -(2 ** 63), 10 ** 30, 1e308, math.inf, math.nan, "", "x" * 5000, "\x00",
                     "../../../etc/passwd", "/etc/passwd", [None] * 3, {"a": {"b": {}}}]


def _walk(v: Any, path: tuple = ()) -> Iterator[tuple]:
    if path:
        yield path
    if isinstance(v, dict):
        for k, x in v.items():
            yield from _walk(x, path + (k,))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from _walk(x, path + (i,))


def _dotted(path: tuple) -> str:
    s = ""
    for p in path:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else p)
    return s


def _mutations(m: dict) -> Iterator[tuple[str, str, Any]]:
    """(field path, what, new manifest): delete, retype, absurd value, for every node."""
    for path in _walk(m):
        def put(new_value, path=path, delete=False):
            c = json.loads(json.dumps(m))
            parent = c
            for p in path[:-1]:
                parent = parent[p]
            if delete:
                del parent[path[-1]]
            else:
                parent[path[-1]] = new_value
            return c
        d = _dotted(path)
        yield d, "deleted", put(None, delete=True)
        for v in WRONG_TYPES + ABSURD:
            yield d, f"= {json.dumps(v)[:40]}", put(v)


# optional fields (a default applies) and list entries whose removal leaves a valid manifest
OPTIONAL = ("created_by", "source", "parity", "chat_template.system", "chat_template.suffix", "vision.resample",
            "sam2.resample")


def _may_accept(path: str, what: str, mutated: dict, orig: dict) -> bool:
    if mutated == orig:  # the value it already had
        return True
    if what == "deleted" and (path in OPTIONAL or path.endswith(".external_data") or path.startswith("source")):
        return True
    if path.startswith("source"):
        return True
    if what == "deleted" and (path.startswith("actions[") or path.startswith("chat_template.stop_words[")
                              or path.startswith("stop_token_ids[")):
        return True
    try:  # a value of the right type in a free-text field, or a dynamic axis renamed
        parse_manifest(mutated)
    except errors.BundleError:
        return False
    # free text, a dynamic axis renamed, another in-vocabulary stop token: valid manifests
    return _is_free(path) or "shape[" in path or path.startswith("stop_token_ids")


def test_manifest_fields_deleted_retyped_absurd(pristine, tmp_path, monkeypatch):
    root = _fresh(pristine, tmp_path / "b")
    orig = _manifest(root)
    bad, n, accepted, named = [], 0, 0, 0
    for path, what, mutated in _mutations(orig):
        n += 1
        if os.environ.get("GONDOLA_HOSTILE_TRACE"):
            print(path, what, flush=True)
        _write(root, mutated)
        outcome, msg = _attempt(root, monkeypatch)
        if outcome == "accepted" and _may_accept(path, what, mutated, orig):
            accepted += 1
            continue
        prefix = f"{root / 'manifest.json'}: "
        if outcome != "error" or not msg.startswith(f"{root}/") or "manifest.json" not in msg:
            bad.append((path, what, outcome, msg[:300]))
            continue
        top = path.split("[")[0].split(".")[0]
        named += msg.startswith(prefix + top) or f"manifest.json as {top}" in msg or f"manifest.json {top}" in msg
    record("bundle_manifest", tried="every node of manifest.json (walked from the file: "
           f"{sum(1 for _ in _walk(orig))} fields and entries) deleted, set to each of {len(WRONG_TYPES)} wrong types "
           f"and {len(ABSURD)} absurd values (negative, 0, 2^63, 1e308, inf, NaN, empty, 5000 chars, NUL, paths "
           "outside, nested junk)", cases=n,
           outcome=f"BundleError naming manifest.json and a field path before any session in {n - accepted - len(bad)}"
           f" (the mutated section named in {named}); {accepted} load as they should (optional fields deleted, "
           "a value it already had, free text, dynamic axes renamed, positive numbers without an upper bound)", failures=len(bad))
    assert not bad, f"{len(bad)} of {n} cases: {bad[:60]}"


# ----------------------------------------------------------------------------------------------
# paths that escape, symlinks, tokenizer, hashes

def _escape_cases(pristine: Path) -> Iterator[tuple[str, Callable[[Path], None]]]:
    outside = pristine.parent / "outside"

    def edit(fn):
        def apply(root):
            m = _manifest(root)
            fn(m, root)
            _write(root, m)
        return apply

    for g in ("vision", "llm", "sam2_decoder"):
        yield f"graphs.{g}.file = ../outside/{g}.onnx", edit(lambda m, r, g=g: m["graphs"][g].__setitem__(
            "file", f"../outside/{g}.onnx"))
        yield f"graphs.{g}.file = absolute", edit(lambda m, r, g=g: m["graphs"][g].__setitem__(
            "file", str(outside / f"{g}.onnx")))
        yield f"graphs.{g}.file = sub/../../outside", edit(lambda m, r, g=g: m["graphs"][g].__setitem__(
            "file", f"sub/../../outside/{g}.onnx"))
        yield f"graphs.{g}.file = backslash", edit(lambda m, r, g=g: m["graphs"][g].__setitem__(
            "file", f"..\\outside\\{g}.onnx"))

        def link(root, g=g):
            (root / f"{g}.onnx").unlink()
            (root / f"{g}.onnx").symlink_to(outside / f"{g}.onnx")
        yield f"{g}.onnx a symlink to an identical file outside", link

        def link_dir(root, g=g):
            (root / "sub").symlink_to(outside)
            m = _manifest(root)
            m["graphs"][g]["file"] = f"sub/{g}.onnx"
            _write(root, m)
        yield f"graphs.{g}.file under a symlinked folder outside", link_dir

        def ext(root, g=g):
            m = _manifest(root)
            m["graphs"][g]["external_data"] = [{"file": f"../outside/{g}.onnx", "sha256": m["graphs"][g]["sha256"]}]
            _write(root, m)
        yield f"graphs.{g}.external_data outside", ext
    yield "tokenizer.file = ../outside", edit(lambda m, r: m["tokenizer"].__setitem__("file", "../outside/tokenizer.json"))

    def link_tok(root):
        (root / "tokenizer.json").unlink()
        (root / "tokenizer.json").symlink_to(outside / "tokenizer.json")
    yield "tokenizer.json a symlink outside", link_tok

    def link_manifest(root):
        shutil.copy(root / "manifest.json", outside / "manifest.json")
        (root / "manifest.json").unlink()
        (root / "manifest.json").symlink_to(outside / "manifest.json")
    yield "manifest.json a symlink outside", link_manifest

    def link_parity(root):
        (root / "parity.json").unlink()
        (root / "parity.json").symlink_to(outside / "parity.json")
    yield "parity.json a symlink outside", link_parity
    yield "parity = ../outside/parity.json", edit(lambda m, r: m.__setitem__("parity", "../outside/parity.json"))

    def unlisted_ext(root):
        (root / "llm.onnx.data").symlink_to(outside / "llm.onnx")
    yield "unlisted llm.onnx.data (a symlink outside)", unlisted_ext


def _tokenizer_cases(pristine: Path) -> Iterator[tuple[str, Callable[[Path], None]]]:
    def rewrite_tok(fn):
        def apply(root):
            tok = json.loads((root / "tokenizer.json").read_text())
            fn(tok)
            (root / "tokenizer.json").write_text(json.dumps(tok))
            m = _manifest(root)
            m["tokenizer"]["sha256"] = sb._sha(root / "tokenizer.json")  # a consistent, hostile bundle
            _write(root, m)
        return apply

    for t in ("[SEG]", "<p>", "</p>", "<img>", "</img>", "<IMG_CONTEXT>"):
        def drop(tok, t=t):
            tok["added_tokens"] = [a for a in tok["added_tokens"] if a["content"] != t]
            tok["model"]["vocab"].pop(t, None)
        yield f"tokenizer without {t}", rewrite_tok(drop)
        yield f"tokenizer with {t} at another id", rewrite_tok(lambda tok, t=t: [
            a.__setitem__("id", a["id"] + 1000) for a in tok["added_tokens"] if a["content"] == t])
    yield "tokenizer not JSON", rewrite_tok(lambda tok: tok.clear())

    def not_json(root):
        (root / "tokenizer.json").write_bytes(b"\x00garbage")
        m = _manifest(root)
        m["tokenizer"]["sha256"] = sb._sha(root / "tokenizer.json")
        _write(root, m)
    yield "tokenizer bytes not JSON (hash updated)", not_json
    yield "tokenizer added_tokens not a list", rewrite_tok(lambda tok: tok.__setitem__("added_tokens", {"a": 1}))


def _hash_cases(pristine: Path) -> Iterator[tuple[str, Callable[[Path], None]]]:
    m = _manifest(pristine)
    refs = [("graphs", g, "sha256") for g in m["graphs"]] + [("tokenizer", "sha256")]
    for ref in refs:
        for how, fn in (("last digit changed", lambda s: s[:-1] + ("0" if s[-1] != "0" else "1")),
                        ("upper case of another file's", None)):
            def apply(root, ref=ref, fn=fn):
                mm = _manifest(root)
                node = mm
                for p in ref[:-1]:
                    node = node[p]
                other = mm["tokenizer"]["sha256"] if ref[0] == "graphs" else mm["graphs"]["llm"]["sha256"]
                node["sha256"] = fn(node["sha256"]) if fn else other.upper()
                _write(root, mm)
            yield f"{'.'.join(ref)}: {how}", apply


@pytest.mark.parametrize("row,cases", [("bundle_escape", _escape_cases), ("bundle_tokenizer", _tokenizer_cases),
                                       ("bundle_hash", _hash_cases)])
def test_escapes_tokenizer_hashes_are_bundle_errors(pristine, tmp_path, monkeypatch, row, cases):
    bad, n = [], 0
    for name, apply in cases(pristine):
        n += 1
        root = _fresh(pristine, tmp_path / "b")
        apply(root)
        outcome, msg = _attempt(root, monkeypatch)
        if outcome != "error" or str(root) not in msg:
            bad.append((name, outcome, msg[:300]))
    tried = {"bundle_escape": "manifest paths with .., absolute, backslashes; graph, tokenizer, manifest, parity "
             "and folders as symlinks to byte-identical files outside; unlisted external data linked outside",
             "bundle_tokenizer": "tokenizer.json (its sha256 updated to match) without each required special "
             "token, with each at another id, empty, not JSON, added_tokens retyped",
             "bundle_hash": "each listed file's sha256 in the manifest off by one digit, or another file's"}[row]
    record(row, tried=tried, cases=n, outcome=f"BundleError naming the file before any session in {n - len(bad)}, "
           "no file outside the bundle opened", failures=len(bad))
    assert not bad, f"{len(bad)} of {n} cases: {bad}"
