"""Content hashing of a bundle's files: each listed file's sha256 against the manifest's, and no
unlisted external data beside a graph."""

from __future__ import annotations

import hashlib
from pathlib import Path, PurePosixPath

from gondola_rt.bundle.schema import MANIFEST, BundleError, Manifest


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def verify_files(root: Path, m: Manifest) -> None:
    """Every listed file exists in the bundle and matches its sha256; no unlisted external data."""
    for ref in m.files():
        p = root / ref.file
        if not p.is_file():
            raise BundleError(f"{p}: missing (listed in {MANIFEST})")
        got = sha256_file(p)
        if got != ref.sha256:
            raise BundleError(f"{p}: sha256 mismatch: the manifest says {ref.sha256}, the file has {got} "
                              "(corrupt or changed after export)")
    if m.parity is not None and not (root / m.parity).is_file():
        raise BundleError(f"{root / m.parity}: missing (listed in {MANIFEST} as parity)")
    # external data beside a graph that the manifest does not list would load unchecked
    listed = {PurePosixPath(r.file).as_posix() for r in m.files()}
    for g in m.graphs.values():
        for p in (root / g.file).parent.glob(PurePosixPath(g.file).name + ".*"):
            rel = p.relative_to(root).as_posix()
            if p.is_file() and rel not in listed:
                raise BundleError(f"{p}: external data of graph {g.name!r} not listed in {MANIFEST} "
                                  f"(graphs.{g.name}.external_data), so it cannot be checked")
