"""PDM-Closed's 0.1 s trajectory as the EP normaliser (issue 12 item 7)."""

from __future__ import annotations

import pytest
import torch

from idol_rl.data.keys import EGO_REAR_AXLE_TO_CENTER
from idol_rl.sim import IDMConfig, PDMScorer, pdm_closed_proposals
from tests.sim.builders import constant_plan, stack_scenes, straight_road
from tests.sim.reference import score_reference


def proposals(builder, cfg: IDMConfig | None = None) -> torch.Tensor:
    """[15, 41, 3] proposals of one hand-built scene."""
    return pdm_closed_proposals(stack_scenes([builder]), cfg)[0]


# --------------------------------------------------------------------------------------
# Item 7: PDM-Closed's 41 states are the EP normaliser's reference
# --------------------------------------------------------------------------------------
def test_the_normaliser_tracks_pdm_closeds_states():
    """By default the scorer tracks PDM-Closed's 41 states as they are (pose 0 included): the
    same numbers as passing ``pdm_closed_states``, and as the reference scorer given them.
    Its 8 poses, passed instead, are re-interpolated from the ego's pose: another normaliser."""
    bd = straight_road(10.0, lanes=2)
    bd.add_object(30.0, 0.0, 0.0, 6.0)  # PDM-Closed follows a slower car
    scenes = stack_scenes([bd])
    scorer = PDMScorer("v1")
    states = scorer.pdm_closed_states(scenes)  # [1, 41, 3]
    assert states.shape == (1, 41, 3)
    torch.testing.assert_close(scorer.pdm_closed(scenes), states[:, 5::5])
    plans = torch.stack([constant_plan(5.0), constant_plan(6.0)])[None]
    default = scorer(scenes, plans)
    given = scorer(scenes, plans, pdm_closed=states)
    for key in (*scorer.metric_keys, "pdms"):
        assert torch.equal(default[key], given[key]), key
    torch.testing.assert_close(default["pdm_closed_reference"][0, 0], states[0].double().float())
    torch.testing.assert_close(default["pdm_closed_trajectory"][0, 0], states[0, 5::5])
    for k in range(2):
        ref = score_reference(scenes[0], plans[0, k], states[0], "v1")
        assert default["ep"][0, k].item() == pytest.approx(ref["ep"], abs=1e-6)
    # the normaliser is the progress of the states tracked as they are
    tracked = scorer.simulate(scenes, states[:, None])  # [1, 1, 41, 11]
    assert default["ep"][0, 0].item() == pytest.approx(default["progress"][0, 0].item() / _centre_progress(tracked[0, 0]), rel=1e-5)
    eight = scorer(scenes, plans, pdm_closed=scorer.pdm_closed(scenes))
    assert not torch.equal(eight["ep"], default["ep"])


def _centre_progress(states: torch.Tensor) -> float:
    """Progress of the box centre along +x (the straight route) over the 41 states."""
    centre_x = states[:, 0] + EGO_REAR_AXLE_TO_CENTER * torch.cos(states[:, 2])
    return float(centre_x[-1] - centre_x[0])


def test_pose_zero_is_the_ego_on_the_chosen_path():
    """NAVSIM's proposals start at the ego's projection on their path, not at the ego: a
    proposal on the +1 m path starts 1 m to the ego's left."""
    props = proposals(straight_road(10.0, lanes=2))
    torch.testing.assert_close(props[:5, 0], torch.zeros(5, 3, dtype=props.dtype))
    torch.testing.assert_close(props[10:, 0, 1], torch.ones(5, dtype=props.dtype))
    torch.testing.assert_close(props[5:10, 0, 1], -torch.ones(5, dtype=props.dtype))
