"""`gondola-rt data validate DIR`: checks a generated dataset folder against its format.

Every problem is one line `FILE[:LINE]: field 'PATH': what is wrong (what was expected)`, e.g.
`planning.jsonl:12: field 'masks[0].rle[2].counts': RLE runs cover 65000 pixels, 'size' 256x256
has 65536`. Checked: the manifest (format, every listed file present with its SHA-256, each
dataset's line count and hash), and every line of the three JSONLs (fields and types, image
files present, one `<image>` per view, the plan text parses and matches the plan and its masks
in [SEG] order, the history parses, every RLE decodes at the view's image size).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator

from gondola_rt.data import rle
from gondola_rt.data.build import DATASETS, MANIFEST, sha256_file
from gondola_rt.data.records import FORMAT, IMAGE_TOKEN, REFER_ANSWER, REFER_QUERY
from gondola_rt.loop.plan_text import PlanParseError, parse_history, parse_plan

MAX_PROBLEMS = 200


class _Line:
    def __init__(self, where: str, problems: list[str]) -> None:
        self.where, self.problems = where, problems

    def bad(self, field: str, message: str) -> None:
        self.problems.append(f"{self.where}: field '{field}': {message}")


def _typed(line: _Line, obj: dict[str, Any], field: str, kind: type | tuple[type, ...], what: str) -> Any:
    if field not in obj:
        line.bad(field, f"missing (expected {what})")
        return None
    v = obj[field]
    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        line.bad(field, f"expected {what}, got {type(v).__name__} {str(v)[:60]!r}")
        return None
    return v


class Validator:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.problems: list[str] = []
        self._sizes: dict[str, tuple[int, int] | None] = {}

    def _image_size(self, rel: str) -> tuple[int, int] | None:
        if rel not in self._sizes:
            p = self.root / rel
            if not p.is_file():
                self._sizes[rel] = None
            else:
                from PIL import Image

                with Image.open(p) as im:
                    self._sizes[rel] = (im.height, im.width)
        return self._sizes[rel]

    # --- the manifest ------------------------------------------------------------------------------
    def manifest(self) -> dict[str, Any] | None:
        path = self.root / MANIFEST
        where = f"{path}"
        if not path.is_file():
            self.problems.append(f"{where}: missing (every dataset folder has one; generate with `gondola-rt data build`, "
                                 "or let an interrupted build finish by rerunning it)")
            return None
        try:
            m = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            self.problems.append(f"{where}: not JSON ({e})")
            return None
        line = _Line(where, self.problems)
        if m.get("format") != FORMAT:
            line.bad("format", f"expected {FORMAT!r}, got {m.get('format')!r}")
        files = _typed(line, m, "files", dict, "an object of path -> sha256")
        for rel, digest in (files or {}).items():
            p = self.root / rel
            if not p.is_file():
                line.bad(f"files[{rel!r}]", f"{p} is missing")
            elif sha256_file(p) != digest:
                line.bad(f"files[{rel!r}]", f"{p} has SHA-256 {sha256_file(p)[:12]}…, the manifest says {digest[:12]}… "
                         "(the file changed after generation; regenerate that episode)")
        datasets = _typed(line, m, "datasets", dict, "an object of dataset -> {file, lines, sha256}") or {}
        for name in DATASETS:
            d = datasets.get(name)
            if not isinstance(d, dict):
                line.bad(f"datasets.{name}", "missing")
                continue
            p = self.root / str(d.get("file", ""))
            if not p.is_file():
                line.bad(f"datasets.{name}.file", f"{p} is missing")
                continue
            n = sum(1 for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip())
            if n != d.get("lines"):
                line.bad(f"datasets.{name}.lines", f"the manifest says {d.get('lines')}, {p.name} has {n}")
            if sha256_file(p) != d.get("sha256"):
                line.bad(f"datasets.{name}.sha256", f"{p.name} does not match the manifest's hash (it changed after "
                         "generation)")
        return m

    # --- lines --------------------------------------------------------------------------------------
    def lines(self, name: str) -> Iterator[tuple[_Line, dict[str, Any]]]:
        path = self.root / f"{name}.jsonl"
        if not path.is_file():
            return
        for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not raw.strip():
                continue
            line = _Line(f"{path.name}:{n}", self.problems)
            try:
                obj = json.loads(raw)
            except json.JSONDecodeError as e:
                self.problems.append(f"{line.where}: not JSON ({e})")
                continue
            if not isinstance(obj, dict):
                self.problems.append(f"{line.where}: expected a JSON object, got {type(obj).__name__}")
                continue
            yield line, obj
            if len(self.problems) >= MAX_PROBLEMS:
                return

    def _images(self, line: _Line, obj: dict[str, Any], field: str = "images") -> list[tuple[int, int] | None]:
        views = _typed(line, obj, "views", list, "a list of view names") or []
        imgs = _typed(line, obj, field, list, "a list of image paths, one per view") or []
        if views and imgs and len(imgs) != len(views):
            line.bad(field, f"{len(imgs)} paths for {len(views)} views")
        sizes = []
        for i, rel in enumerate(imgs):
            if not isinstance(rel, str):
                line.bad(f"{field}[{i}]", f"expected a path string, got {type(rel).__name__}")
                sizes.append(None)
                continue
            s = self._image_size(rel)
            if s is None:
                line.bad(f"{field}[{i}]", f"{self.root / rel} is missing")
            sizes.append(s)
        return sizes

    def _rles(self, line: _Line, field: str, value: Any, sizes: list[tuple[int, int] | None]) -> None:
        if not isinstance(value, list) or len(value) != len(sizes):
            line.bad(field, f"expected a list of {len(sizes)} RLE masks (one per view), got "
                     f"{len(value) if isinstance(value, list) else type(value).__name__}")
            return
        for v, (r, size) in enumerate(zip(value, sizes)):
            try:
                m = rle.decode(r)
            except rle.RLEError as e:
                msg = str(e)
                sub = "" if msg.startswith("an RLE") else ".size" if msg.startswith("RLE 'size'") else ".counts"
                line.bad(f"{field}[{v}]{sub}", msg)
                continue
            if size is not None and m.shape != size:
                line.bad(f"{field}[{v}].size", f"mask is {m.shape[0]}x{m.shape[1]}, its image is {size[0]}x{size[1]}")

    def _conversation(self, line: _Line, obj: dict[str, Any], num_views: int) -> list[dict[str, Any]]:
        conv = _typed(line, obj, "conversations", list, "a list of {from, value} turns") or []
        for i, turn in enumerate(conv):
            want = "human" if i % 2 == 0 else "gpt"
            if not isinstance(turn, dict) or turn.get("from") != want or not isinstance(turn.get("value"), str):
                line.bad(f"conversations[{i}]", f"expected {{'from': {want!r}, 'value': str}}, got {str(turn)[:80]}")
                return []
        if conv:
            n = conv[0]["value"].count(IMAGE_TOKEN)
            if n != num_views:
                line.bad("conversations[0].value", f"{n} {IMAGE_TOKEN} tokens for {num_views} views")
        if len(conv) % 2:
            line.bad("conversations", f"{len(conv)} turns: the last human turn has no answer")
        return conv

    def planning_line(self, line: _Line, obj: dict[str, Any]) -> None:
        sizes = self._images(line, obj)
        if "depth" in obj:
            self._images(line, obj, "depth")
        _typed(line, obj, "instruction", str, "the instruction text")
        history = _typed(line, obj, "history", list, "a list of completed plans (history text)")
        if history:
            try:
                parsed = parse_history(", ".join(history))
                if len(parsed) != len(history):
                    line.bad("history", f"{len(history)} items read back as {len(parsed)} plans")
            except PlanParseError as e:
                line.bad("history", str(e))
        conv = self._conversation(line, obj, len(sizes))
        plan = _typed(line, obj, "plan", dict, "{action, object_phrase, location_phrase, text}")
        masks = _typed(line, obj, "masks", list, "a list of phrase masks in [SEG] order")
        if not conv or plan is None or masks is None:
            return
        target = conv[-1]["value"]
        try:
            p = parse_plan(target)
        except PlanParseError as e:
            line.bad(f"conversations[{len(conv) - 1}].value", str(e))
            return
        if target != plan.get("text"):
            line.bad("plan.text", f"{plan.get('text')!r} differs from the answer {target!r}")
        for key, want in (("action", p.action), ("object_phrase", p.object_phrase), ("location_phrase", p.location_phrase)):
            if plan.get(key) != want:
                line.bad(f"plan.{key}", f"{plan.get(key)!r}, the answer says {want!r}")
        if len(masks) != p.seg_count:
            line.bad("masks", f"{len(masks)} masks for {p.seg_count} [SEG] tokens in the answer")
            return
        phrases = [ph for ph in (p.object_phrase, p.location_phrase) if ph is not None]
        for i, (m, label, phrase) in enumerate(zip(masks, p.seg_labels, phrases)):
            if not isinstance(m, dict):
                line.bad(f"masks[{i}]", f"expected an object, got {type(m).__name__}")
                continue
            if m.get("label") != label:
                line.bad(f"masks[{i}].label", f"expected {label} ([SEG] {i + 1} of the answer), got {m.get('label')!r}")
            if m.get("phrase") != phrase:
                line.bad(f"masks[{i}].phrase", f"expected {phrase!r} (the answer's phrase), got {m.get('phrase')!r}")
            self._rles(line, f"masks[{i}].rle", m.get("rle"), sizes)

    def referring_line(self, line: _Line, obj: dict[str, Any]) -> None:
        sizes = self._images(line, obj)
        objects = _typed(line, obj, "objects", list, "a list of {name, rle}") or []
        conv = self._conversation(line, obj, len(sizes))
        if conv and len(conv) != 2 * len(objects):
            line.bad("conversations", f"{len(conv)} turns for {len(objects)} objects (one question and answer each)")
            return
        for i, o in enumerate(objects):
            name = o.get("name") if isinstance(o, dict) else None
            if not isinstance(name, str) or not name.strip():
                line.bad(f"objects[{i}].name", f"expected a non-empty name, got {name!r}")
                continue
            if conv:
                q, a = conv[2 * i]["value"], conv[2 * i + 1]["value"]
                if not q.endswith(REFER_QUERY.format(name=name)):
                    line.bad(f"conversations[{2 * i}].value", f"expected the query for {name!r}, got {q[-60:]!r}")
                if a != REFER_ANSWER:
                    line.bad(f"conversations[{2 * i + 1}].value", f"expected {REFER_ANSWER!r}, got {a!r}")
            self._rles(line, f"objects[{i}].rle", o.get("rle"), sizes)

    def run(self) -> list[str]:
        if not self.root.is_dir():
            return [f"{self.root}: not a directory (expected a folder written by `gondola-rt data build`)"]
        self.manifest()
        for name in DATASETS:
            path = self.root / f"{name}.jsonl"
            if not path.is_file():
                if not any(str(path) in p for p in self.problems):
                    self.problems.append(f"{path}: missing")
                continue
            for line, obj in self.lines(name):
                if obj.get("dataset") != name:
                    line.bad("dataset", f"expected {name!r}, got {obj.get('dataset')!r}")
                if name == "referring":
                    self.referring_line(line, obj)
                else:
                    self.planning_line(line, obj)
            if len(self.problems) >= MAX_PROBLEMS:
                self.problems.append(f"... stopped after {MAX_PROBLEMS} problems")
                break
        return self.problems


def validate(root: str | Path) -> list[str]:
    """The problems of a dataset folder (empty: valid)."""
    return Validator(root).run()
