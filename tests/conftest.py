"""Shared test set-up: CUDA-marked tests run where torch sees a GPU and are skipped elsewhere."""

import pytest
import torch


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device (none visible to torch)")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def gen():
    """A seeded torch generator, so every test draws the same random scenes."""
    return torch.Generator().manual_seed(1234)
