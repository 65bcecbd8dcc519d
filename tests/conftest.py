"""Shared fixtures: tiny analytic scenes whose answers are known by hand."""

from __future__ import annotations

from pathlib import Path

import pytest
from tiny_capture import write_tiny_capture

REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def real_data(name: str) -> Path:
    """Path of a folder of ``../shared/data/real``; skips the test when it is absent."""
    path = REAL_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (it lives in ../shared/data/real beside the checkout)")
    return path


@pytest.fixture
def tiny_capture(tmp_path: Path) -> Path:
    return write_tiny_capture(tmp_path / "capture")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    """A fused dataset of 10 tiny analytic images (``build_dataset``, seed 0), made once per test module."""
    from rgbdman.dataset import build_dataset

    root = tmp_path_factory.mktemp("tinyds")
    cap = write_tiny_capture(root / "capture", n_images=10)
    build_dataset(cap, root / "dataset", seed=0, progress=False)
    return root / "dataset"


@pytest.fixture(scope="session")
def twin_model(tmp_path_factory):
    """Six twin scenes (true calibration) and an rgbd detector over-fitted on them (~2.5 minutes on 2 cores)."""
    from twin_model import make_twin_model

    return make_twin_model(tmp_path_factory.mktemp("twin_model"))
