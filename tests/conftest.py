"""Shared test set-up: tests marked ``cuda`` are skipped where no CUDA device is available, and
``tiny_config``, the config file of a run small enough for any test."""

import pytest
import torch


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


#: A reconstruction of 3 frames of 16 x 16 pixels with 128 particles, checkpointed every frame.
TINY_RUN = """\
name: tiny
device: cpu
scene: {resolution: 16, frames: 3}
fluid: {spacing: 0.125, depth: 0.2}
guidance: {settle_time: 0.05}
output: {image_every: 0, points_every: 0, checkpoint_every: 1, render_video: false}
"""


@pytest.fixture
def tiny_config(tmp_path):
    """The path of a written :data:`TINY_RUN` config (``load_config(path, overrides)``)."""
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY_RUN)
    return path
