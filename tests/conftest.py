"""Shared fixtures: body models are built once per test session (Anny's cache makes this ~1 s)."""

from __future__ import annotations

import os
import warnings

import pytest
import torch

os.environ.setdefault("PYTHONHASHSEED", "0")
torch.set_num_threads(2)
warnings.filterwarnings("ignore", category=DeprecationWarning)


@pytest.fixture(scope="session")
def anny_full():
    import everybody as eb

    return eb.body.load("anny")


@pytest.fixture(scope="session")
def anny_coarse():
    import everybody as eb

    return eb.body.load("anny", topology="notoes_collapse10pc")
