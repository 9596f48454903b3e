"""Write docs/reliability.md's table from the counts the reliability tests leave in
results/reliability/ (the normal suite's short run) and results/reliability-long/ (a long fuzz run).

    python scripts/reliability_table.py --run             # run the tests (short), then write the table
    python scripts/reliability_table.py --long-python 1000000  # the Python fuzz tests alone, 10^6 examples
                                                          # per entry point (seeded random draws)
    python scripts/reliability_table.py --run --long-faults 100000  # also every fault-matrix point and
                                                          # 100000 random poses at the UR emulator
    python scripts/reliability_table.py --rust --long-rust 1000000  # only the Rust proptest harnesses:
                                                          # at their default 256 cases, then 10^6 each
    python scripts/reliability_table.py                   # only rewrite the table from the JSON files

The soak's long run is scripts/soak.py with --reliability-dir results/reliability-long (its
docstring has the command); --run runs only its short test.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHORT, LONG = ROOT / "results" / "reliability", ROOT / "results" / "reliability-long"
DOC = ROOT / "docs" / "reliability.md"
TESTS = ["tests/test_bundle_hostile.py", "tests/test_fuzz_core.py", "tests/test_fault_matrix.py",
         "tests/test_resource_limits.py", "tests/test_soak.py"]
PANIC_TEST = "tests/test_ort_op_panic.py"
# The proptest harnesses of the pure-Rust core (rust_core/tests/<name>.rs); each writes one
# fuzz_rust_<entry>.json per entry point. CI runs them at 256 cases through `cargo test --release`.
RUST_HARNESSES = ["fuzz_ptv3", "fuzz_fusion", "fuzz_int4"]
RUST_ROWS = ["ptv3", "backproject", "crop_mask", "voxel_downsample", "dbscan_clean", "sample_indices",
             "policy_features", "robot_model", "fuser", "q4_matmul", "q4_gemv", "decode_layer", "decode_head"]
ROWS = ["bundle_files", "bundle_manifest", "bundle_escape", "bundle_tokenizer", "bundle_hash", "fuzz_backproject",
        "fuzz_cloud_steps", "fuzz_fuser", "fuzz_ptv3", "fuzz_matmul_q4", *(f"fuzz_rust_{e}" for e in RUST_ROWS),
        "ort_op_panic", "fault_matrix", "random_poses", "disk_full", "bundle_memory", "camera_busy", "soak"]
PY_FUZZ_ROWS = ["fuzz_backproject", "fuzz_cloud_steps", "fuzz_fuser", "fuzz_ptv3", "fuzz_matmul_q4"]
OP_LONG = 20_000  # the MatMulQ4 row's long run: one onnxruntime session per example (~7 ms each)
BEGIN, END = "<!-- table: scripts/reliability_table.py -->", "<!-- end table -->"


def _pytest(files: list[str], env: dict, junit: Path | None = None) -> int:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *files]
    if junit is not None:
        cmd.append(f"--junitxml={junit}")
    return subprocess.call(cmd, cwd=ROOT, env=env)


def run() -> int:
    env = dict(os.environ, GONDOLA_RELIABILITY_DIR=str(SHORT))
    SHORT.mkdir(parents=True, exist_ok=True)
    for p in SHORT.glob("*.json"):  # a failing test writes no counts: no stale row
        p.unlink()
    rc = _pytest(TESTS, env)
    junit = SHORT / "ort_op_panic.xml"
    rc_panic = _pytest([PANIC_TEST], env, junit)
    suite = ET.parse(junit).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    n, bad = int(suite.get("tests")), int(suite.get("failures")) + int(suite.get("errors"))
    (SHORT / "ort_op_panic.json").write_text(json.dumps({
        "row": "ort_op_panic", "cases": n, "failures": bad, "tried": f"{PANIC_TEST}: a deliberate panic in "
        "MatMulQ4's kernel creation and in its compute (GONDOLA_TEST_PANIC), and the op without it",
        "outcome": f"{n - bad} of {n} tests pass: the panic is an onnxruntime error naming the op, and the same "
        "process runs a normal inference afterwards"}, indent=1) + "\n")
    rc_cargo = _cargo(SHORT, None)
    return rc or rc_panic or rc_cargo


def run_long_python(examples: int) -> int:
    """tests/test_fuzz_core.py at `examples` per entry point, drawn from seeded `random.Random`s
    (GONDOLA_FUZZ_BACKEND=random: hypothesis's own engine would take hours per 10^6)."""
    LONG.mkdir(parents=True, exist_ok=True)
    for row in PY_FUZZ_ROWS:
        (LONG / f"{row}.json").unlink(missing_ok=True)
    env = dict(os.environ, GONDOLA_RELIABILITY_DIR=str(LONG), GONDOLA_FUZZ_BACKEND="random",
               GONDOLA_FUZZ_EXAMPLES=str(examples), GONDOLA_FUZZ_OP_EXAMPLES=str(min(examples, OP_LONG)))
    return _pytest(["tests/test_fuzz_core.py"], env)


def run_long_faults(poses: int) -> int:
    env = dict(os.environ, GONDOLA_RELIABILITY_DIR=str(LONG), GONDOLA_FAULT_MATRIX="full",
               GONDOLA_FAULT_POSES=str(poses))
    LONG.mkdir(parents=True, exist_ok=True)
    for row in ("fault_matrix", "random_poses"):
        (LONG / f"{row}.json").unlink(missing_ok=True)
    return _pytest(["tests/test_fault_matrix.py"], env)


def _cargo(out: Path, cases: int | None) -> int:
    """The proptest harnesses of the pure-Rust core at `cases` cases per entry point (None: their
    default, 256), in one cargo run (a test build; the Python extension is not rebuilt)."""
    out.mkdir(parents=True, exist_ok=True)
    for row in RUST_ROWS:  # a failing harness writes no counts: no stale row
        (out / f"fuzz_rust_{row}.json").unlink(missing_ok=True)
    env = dict(os.environ, GONDOLA_RELIABILITY_DIR=str(out))
    if cases:
        env["PROPTEST_CASES"] = str(cases)
    tests = [a for h in RUST_HARNESSES for a in ("--test", h)]
    return subprocess.call(["cargo", "test", "--release", "--no-fail-fast", *tests], cwd=ROOT / "rust_core", env=env)


def _load(d: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(d.glob("*.json"))} if d.is_dir() else {}


def table() -> str:
    short, long = _load(SHORT), _load(LONG)
    lines = ["| Row | What was tried | Cases (normal suite) | Cases (long run) | What happened | Failures |",
             "|---|---|---|---|---|---|"]
    for row in ROWS:
        s = short.get(row)
        if s is None:
            lines.append(f"| {row} | (no counts: the test failed or was not run) | | | | |")
            continue
        lg = long.get(row)
        long_cases = f"{lg['cases']:,} ({lg['outcome']})" if lg else "—"
        cell = lambda t: re.sub(r"\s+", " ", str(t)).replace("|", "\\|")  # noqa: E731
        lines.append(f"| {row} | {cell(s['tried'])} | {s['cases']:,} | {cell(long_cases)} | {cell(s['outcome'])} | "
                     f"{s['failures'] + (lg['failures'] if lg else 0)} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="store_true", help="run the reliability tests first")
    ap.add_argument("--long-python", type=int, metavar="N",
                    help=f"also run the Python fuzz tests alone at N examples per entry point (MatMulQ4: at most "
                    f"{OP_LONG:,}) into the long-run column")
    ap.add_argument("--rust", action="store_true",
                    help="run only the Rust proptest harnesses, at their default 256 cases, into the normal-suite "
                    "column (--run runs them too)")
    ap.add_argument("--long-rust", type=int, metavar="N",
                    help="also run the Rust proptest harnesses alone at N cases per entry point into the long-run "
                    "column")
    ap.add_argument("--long-faults", type=int, metavar="N",
                    help="with --run: also every point of the fault matrix and N random poses at the UR emulator")
    a = ap.parse_args()
    rc = run() if a.run else 0
    if a.rust and not a.run:
        rc = _cargo(SHORT, None) or rc
    if a.long_python:
        rc = run_long_python(a.long_python) or rc
    if a.long_rust:
        rc = _cargo(LONG, a.long_rust) or rc
    if a.run and a.long_faults:
        rc = run_long_faults(a.long_faults) or rc
    text = DOC.read_text()
    if BEGIN not in text or END not in text:
        print(f"{DOC}: no {BEGIN} ... {END} block to fill", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN, 1)
    DOC.write_text(head + BEGIN + "\n" + table() + "\n" + END + rest.split(END, 1)[1])
    print(f"wrote {DOC.relative_to(ROOT)}")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
