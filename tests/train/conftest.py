"""The training tests: torch, a synthetic dataset folder (synthetic_data.py), one CPU thread."""

from __future__ import annotations

import pathlib
import sys

import pytest
import torch

_HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE))  # synthetic_data
sys.path.append(str(_HERE.parent.parent))  # the repo root: `train` and `export` import as packages

from synthetic_data import write_dataset  # noqa: E402


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> pathlib.Path:
    return write_dataset(tmp_path_factory.mktemp("nano-data"), episodes=4, seed=0)


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
