"""The ``cuda`` marker of the tests that need a GPU (``pytest -m cuda`` selects them): skipped,
with the reason, where torch sees no CUDA device."""

from __future__ import annotations

import pytest
import torch

#: ``pytestmark = CUDA`` in a module of GPU tests
CUDA = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (torch sees none)")]
