"""Fixtures of the model tests: one hand layer and one batch of crops."""

import pytest
import torch

from handuq.hand import HandLayer


@pytest.fixture(scope="session")
def hand_layer():
    return HandLayer()


@pytest.fixture(scope="session")
def img():
    """``(2, 3, 128, 128)`` random crops."""
    return torch.randn(2, 3, 128, 128, generator=torch.Generator().manual_seed(0))
