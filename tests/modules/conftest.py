"""The planner tests run their many small forwards on one thread: on a shared 2-core
machine two OpenMP threads per process make small kernels up to 10x slower."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
