"""The scorer on a GPU (``cuda`` marker, skipped without one) gives the CPU's sub-metrics and
PDMS / EPDMS up to float rounding (a sub-metric at a threshold may flip on a rare candidate)."""

from __future__ import annotations

import pytest
import torch

from idol_rl.data import load_scenes
from idol_rl.sim import PDMScorer
from tests.cuda import CUDA
from tests.modules.helpers import arc_anchors

pytestmark = CUDA


@pytest.mark.parametrize(("version", "traffic"), [("v1", "log"), ("v2", "log"), ("v2", "reactive")])
def test_the_scorer_on_cuda_matches_the_cpu(small_dataset, version, traffic):
    scenes = load_scenes(small_dataset[0])[:8].to_tensordict()
    k = 64 if traffic == "log" else 16
    traj = arc_anchors(k)[None].expand(8, k, 8, 3).contiguous()  # [8, K, 8, 3]: standstill to 15 m/s, both ways
    scorer = PDMScorer(version, traffic=traffic)
    cpu = scorer(scenes, traj)
    gpu = scorer(scenes.to("cuda"), traj.cuda())
    torch.testing.assert_close(scorer.pdm_closed_states(scenes.to("cuda")).cpu(), scorer.pdm_closed_states(scenes), atol=1e-3, rtol=1e-4)
    for key in (*scorer.metric_keys, scorer.aggregate_key):
        a, b = cpu[key].double(), gpu[key].cpu().double()
        assert gpu[key].device.type == "cuda" and a.shape == b.shape == (8, k), key
        close = torch.isclose(a, b, atol=1e-4, rtol=1e-4)
        assert close.double().mean() >= 0.99, (key, int((~close).sum()), a[~close][:5], b[~close][:5])
        assert (a - b).abs().mean() <= 1e-3, key
