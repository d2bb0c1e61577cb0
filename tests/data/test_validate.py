"""The scene contract: validate() names the key, the expected and the actual shape / dtype."""

from __future__ import annotations

import pytest
import torch

from idol_rl.data import SCENE_KEYS, SceneValidationError, describe, validate
from idol_rl.data import keys as K


def test_generated_scenes_follow_the_contract(family_scenes):
    validate(family_scenes)
    validate(family_scenes[0])  # one scene, batch size []


def test_missing_key_is_named(family_scenes):
    td = family_scenes.clone()
    del td["world", "map", "lane_width"]
    with pytest.raises(SceneValidationError, match=r"missing key 'world\.map\.lane_width'.*\[12, S\]"):
        validate(td)


def test_wrong_fixed_shape_names_expected_and_actual(family_scenes):
    td = family_scenes.clone()
    td["expert", "trajectory"] = torch.zeros(12, 6, 3)
    with pytest.raises(SceneValidationError, match=r"'expert\.trajectory': expected shape \[12, 8, 3\], got \[12, 6, 3\]"):
        validate(td)


def test_inconsistent_symbolic_size(family_scenes):
    td = family_scenes.clone()
    m = td["world", "objects", "size"].shape[1]
    td["world", "objects", "class"] = torch.zeros(12, m + 1, dtype=torch.int64)
    with pytest.raises(SceneValidationError, match=rf"size 'M' is {m + 1}"):
        validate(td)


def test_wrong_dtype(family_scenes):
    td = family_scenes.clone()
    td["world", "objects", "valid"] = td["world", "objects", "valid"].float()
    with pytest.raises(SceneValidationError, match=r"'world\.objects\.valid': expected dtype torch\.bool, got torch\.float32"):
        validate(td)


@pytest.mark.parametrize("bad,label", [(float("nan"), "1 NaN"), (float("inf"), "0 NaN, 1 inf")])
def test_non_finite_values(family_scenes, bad, label):
    td = family_scenes.clone()
    td["world", "ego", "pose"][3, 20, 1] = bad
    with pytest.raises(SceneValidationError, match=rf"'world\.ego\.pose': 1 non-finite values \({label}"):
        validate(td)
    validate(td, check_finite=False)


def test_several_problems_are_all_reported(family_scenes):
    td = family_scenes.clone()
    del td["obs", "ego_status"]
    td["obs", "history"] = torch.zeros(12, 3, 3)
    with pytest.raises(SceneValidationError) as err:
        validate(td)
    assert "obs.ego_status" in str(err.value) and "obs.history" in str(err.value)


def test_optional_groups_checked_only_when_present(family_scenes):
    td = family_scenes.clone()
    validate(td)  # no camera: fine
    td["obs", "camera"] = torch.zeros(12, 3, 32, 64)  # float, the contract says uint8
    with pytest.raises(SceneValidationError, match="obs.camera': expected dtype torch.uint8"):
        validate(td)


def test_contract_is_self_consistent():
    names = [s.name for s in K.ALL_KEYS]
    assert len(names) == len(set(names)), "a key is declared twice"
    assert K.NUM_LOG == 66 and K.CURRENT_INDEX == 15
    assert K.CURRENT_INDEX + 40 + 9 < K.NUM_LOG, "TTC needs objects up to t = 4.9 s"
    table = describe(SCENE_KEYS)
    assert all(s.name in table for s in SCENE_KEYS)
