"""Shared test fixtures: locating ../shared/zeggs, tiny helpers, deterministic torch."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _find_zeggs() -> Path | None:
    env = os.environ.get("ZEGGS_SHARED")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "zeggs"]:
        if (cand / "data_definition.json").is_file():
            return cand
    return None


ZEGGS_DIR = _find_zeggs()
if ZEGGS_DIR is None:
    print("NOTE: ../shared/zeggs not found; tests marked 'needs_zeggs' are skipped")


@pytest.fixture
def zeggs_dir() -> Path:
    """The ZeroEGGS reference files (skips, saying why, when they are absent)."""
    if ZEGGS_DIR is None:
        pytest.skip("../shared/zeggs is not beside this checkout (set ZEGGS_SHARED to point at it)")
    return ZEGGS_DIR


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(autouse=True)
def _torch_threads():
    try:
        import torch
    except ImportError:
        yield
        return
    torch.set_num_threads(2)
    yield
