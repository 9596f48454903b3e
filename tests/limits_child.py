"""Runs `gondola-rt ARGS...` in this process with the disk made full after the recorder has
written N steps (tests/test_resource_limits.py), so the recording has steps to keep:

    python tests/limits_child.py --fill fsize --after-steps 1 -- --sim --record DIR ...
    python tests/limits_child.py --fill disk --fill-path MOUNT/filler --after-steps 1 -- ...

`fsize` lowers RLIMIT_FSIZE to --fsize bytes (smaller than a step's arrays, larger than the
JSON lines): the kernel then refuses a write past it with EFBIG (SIGXFSZ is ignored, as CPython
sets it at start-up). `disk` writes --fill-path until the filesystem it is on (a small tmpfs)
answers ENOSPC. Either way the error comes from the OS, at the recorder's next write.
"""

from __future__ import annotations

import argparse
import errno
import resource
import signal
import sys
from pathlib import Path

sys.path.append(str(Path(__file__).resolve().parents[1]))


def fill_disk(path: Path) -> int:
    """Write zeros to `path` until the filesystem is full (in ever smaller blocks); the bytes written."""
    n = 0
    with open(path, "wb", buffering=0) as f:
        for size in (1 << 16, 1 << 12, 1):
            block = b"\0" * size
            while True:
                try:
                    n += f.write(block) or 0
                except OSError as e:
                    if e.errno != errno.ENOSPC:
                        raise
                    break
    return n


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fill", choices=("fsize", "disk"), required=True)
    ap.add_argument("--after-steps", type=int, required=True)
    ap.add_argument("--fsize", type=int, default=64 * 1024)
    ap.add_argument("--fill-path", type=Path)
    ap.add_argument("argv", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    argv = a.argv[1:] if a.argv[:1] == ["--"] else a.argv
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    from gondola_rt import record

    real = record.EpisodeRecorder.record_step

    def record_step(self, *args, **kw):
        out = real(self, *args, **kw)
        if self.num_steps == a.after_steps:
            if a.fill == "fsize":
                resource.setrlimit(resource.RLIMIT_FSIZE, (a.fsize, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
            else:
                print(f"limits_child: filled the disk with {fill_disk(a.fill_path)} bytes", file=sys.stderr, flush=True)
        return out

    record.EpisodeRecorder.record_step = record_step
    from gondola_rt.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
