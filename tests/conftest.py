from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("CPS_BENCH_QUIET", "1")
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
