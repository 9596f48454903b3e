"""Content hashing of a bundle's files: each listed file's sha256 against the manifest's, and no
unlisted external data beside a graph."""

from __future__ import annotations

import hashlib
from pathlib import Path, PurePosixPath

from gondola_rt.bundle.schema import MANIFEST, BundleError, FileRef, Manifest


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def inside(root: Path, rel: str, what: str) -> Path:
    """root/rel, refused when it resolves outside root (a symlink to a file or folder elsewhere):
    everything a bundle loads must be the bundle's own, read from its directory."""
    p = root / rel
    try:
        real, base = p.resolve(), root.resolve()
    except (OSError, RuntimeError) as e:  # a name the OS refuses, a symlink loop
        raise BundleError(f"{p}: cannot be resolved ({what}): {e}") from None
    if not real.is_relative_to(base):
        raise BundleError(f"{p}: resolves to {real}, outside the bundle directory {base} ({what}; copy the file "
                          "into the bundle instead of linking it)")
    return p


def _refs(m: Manifest) -> list[tuple[str, FileRef]]:
    """Every listed file with the manifest field that lists it."""
    out = []
    for g in m.graphs.values():
        out.append((f"graphs.{g.name}.file", FileRef(g.file, g.sha256)))
        out += [(f"graphs.{g.name}.external_data[{i}].file", r) for i, r in enumerate(g.external_data)]
    return out + [("tokenizer.file", m.tokenizer)]


def verify_files(root: Path, m: Manifest) -> None:
    """Every listed file exists in the bundle and matches its sha256; no unlisted external data."""
    for where, ref in _refs(m):
        p = inside(root, ref.file, f"{MANIFEST} {where}")
        try:
            if not p.is_file():
                raise BundleError(f"{p}: missing (listed in {MANIFEST} as {where})")
            got = sha256_file(p)
        except OSError as e:
            raise BundleError(f"{p}: cannot be read (listed in {MANIFEST} as {where}): {e}") from None
        if got != ref.sha256:
            raise BundleError(f"{p}: sha256 mismatch: the manifest says {ref.sha256}, the file has {got} "
                              f"({MANIFEST} {where.rsplit('.', 1)[0]}.sha256; corrupt or changed after export)")
    if m.parity is not None:
        p = inside(root, m.parity, f"{MANIFEST} parity")
        try:
            if not p.is_file():
                raise BundleError(f"{p}: missing (listed in {MANIFEST} as parity)")
        except OSError as e:
            raise BundleError(f"{p}: cannot be read (listed in {MANIFEST} as parity): {e}") from None
    # external data beside a graph that the manifest does not list would load unchecked
    listed = {PurePosixPath(r.file).as_posix() for r in m.files()}
    for g in m.graphs.values():
        for p in (root / g.file).parent.glob(PurePosixPath(g.file).name + ".*"):
            rel = p.relative_to(root).as_posix()
            if p.is_file() and rel not in listed:
                raise BundleError(f"{p}: external data of graph {g.name!r} not listed in {MANIFEST} "
                                  f"(graphs.{g.name}.external_data), so it cannot be checked")
