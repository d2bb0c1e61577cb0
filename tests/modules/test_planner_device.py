"""The planner on a GPU (``cuda`` marker, skipped without one): the CPU's weights give the
CPU's outputs (TF32 off, so the comparison is of float32 on both), and a training step runs."""

from __future__ import annotations

import pytest
import torch

from tests.cuda import CUDA
from tests.modules.helpers import build, loss_outputs, make_obs

pytestmark = CUDA


@pytest.mark.parametrize("model", ["idol_small", "idol_paper"])
def test_the_planner_on_cuda_matches_the_cpu(model, monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # convolutions in float32, as on the CPU
    precision = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")  # matmuls too (the default, set here in case a caller lowered it)
    try:
        _compare(model)
    finally:
        torch.set_float32_matmul_precision(precision)


def _compare(model: str) -> None:
    planner = build(model).eval()
    obs = make_obs(planner.config, 2)
    with torch.no_grad():
        cpu = planner(obs.clone())
        gpu = planner.cuda()(obs.to("cuda"))
    for key in (("plan", "trajectory"), ("plan", "score"), ("plan", "offset")):
        torch.testing.assert_close(gpu.get(key).cpu(), cpu.get(key), atol=2e-3, rtol=1e-3, msg=str(key))
    planner.train()
    out = planner(obs[:1].to("cuda"))  # one scene: idol_paper's training step at its sizes
    sum(t.float().mean() for t in loss_outputs(planner, out)).backward()
    assert all(p.grad is None or p.grad.device.type == "cuda" for p in planner.parameters())
