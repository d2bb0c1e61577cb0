"""``idol-rl viz`` on a tiny run: a 3-scene test split with its feature cache, an untrained
idol_small checkpoint, csv logs and a report.json; every key of configs/viz.yaml is given,
bad input is refused naming what is wrong, before anything is written."""

from __future__ import annotations

import pytest
import torch
from matplotlib.image import imread
from omegaconf import OmegaConf

from idol_rl.cli import compose, main
from tests.viz.test_run import fake_run


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from idol_rl.data.keys import Split
    from idol_rl.modules import IDOLPlanner
    from idol_rl.sensors.features import build_feature_cache, configured_sensors
    from idol_rl.trainers.common import prepare_split, save_checkpoint, sensor_overrides
    from tests.modules.helpers import arc_anchors

    tmp = tmp_path_factory.mktemp("viz_run")
    run = fake_run(tmp)  # csv logs and report.json
    cfg = compose("pretrain", [f"data.root={tmp / 'data'}", "data.test_scenes=3", "data.workers=1", f"run_dir={run}"])
    test = prepare_split(cfg.world, Split.TEST, 3, 0, tmp / "data", 1, False)
    build_feature_cache(test, configured_sensors(sensor_overrides(cfg.model)), workers=1, progress=False)
    torch.manual_seed(0)
    planner = IDOLPlanner.from_config(OmegaConf.to_container(cfg.model), anchors=arc_anchors(int(cfg.model.num_anchors)))
    save_checkpoint(run, {"config": OmegaConf.to_container(cfg, resolve=True), "model_config": planner.config_dict(),
                          "anchors": planner.anchors, "model": planner.state_dict()})
    return run


def test_viz_writes_every_picture_with_stable_names(tiny_run, tmp_path, capsys):
    out = tmp_path / "pictures"
    threads = torch.get_num_threads()
    try:
        code = main(["viz", f"checkpoint={tiny_run}", f"out={out}", "scenes=[2]", "pictures=[bev,inputs,curves,submetrics]",
                     f"report={tiny_run / 'report.json'}", "reward_candidates=candidate", "batch_size=1", "dpi=40", "threads=1"])
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    names = {"scene_2_bev.png", "scene_2_inputs.png", "curves.png", "submetrics.png"}
    assert {p.name for p in out.iterdir()} == names
    text = capsys.readouterr().out
    assert all(f"wrote {out / n}" in text for n in names)
    assert imread(out / "scene_2_bev.png").shape[:2] == (round(8.5 * 40), 12 * 40)  # dpi read


def test_viz_selectors_and_defaults(tiny_run, capsys):
    assert main(["viz", f"checkpoint={tiny_run / 'checkpoint.pt'}", "scenes=regret:1", "pictures=[bev]"]) == 0
    text = capsys.readouterr().out
    assert "scenes=regret:1: " in text and "oracle" in text
    written = sorted(p.name for p in (tiny_run / "viz").iterdir())  # out=null: RUN/viz
    assert len(written) == 1 and written[0].startswith("scene_") and written[0].endswith("_bev.png")


def test_viz_episode_animates_the_planner_in_the_closed_loop(tiny_run, tmp_path, capsys):
    import imageio.v3 as iio

    out = tmp_path / "episodes"
    assert main(["viz", f"checkpoint={tiny_run}", f"out={out}", "scenes=[1]", "pictures=[episode]", "episode_steps=1", "threads=1"]) == 0
    assert [p.name for p in out.iterdir()] == ["episode_1.gif"]
    assert iio.imread(out / "episode_1.gif", index=None).shape[:2] == (2, 480)  # the start and one plan
    assert "episode from scene 1: 1 plans, mean pdms " in capsys.readouterr().out


@pytest.mark.parametrize(("args", "says"), [
    (["checkpoint=/no/such/run"], "checkpoint=/no/such/run: no run folder or checkpoint file there"),
    (["scenes=[1,3]"], "scenes=[1, 3]: scene index 3 is out of range: the split has 3 scenes (0..2)"),
    (["scenes=9"], "scenes=9: the first N scenes need 1 <= N <= 3"),
    (["scenes=best:2"], "scenes='best:2': unknown selector"),
    (["pictures=[bev,movie]"], "key 'pictures' must be a non-empty list of ['bev', 'inputs', 'episode', 'curves', 'submetrics']"),
    (["episode_steps=0"], "key 'episode_steps' must be >= 1, got 0"),
    (["report=/no/report.json"], "report=/no/report.json: no such file or folder"),
    (["dpi=0"], "key 'dpi' must be >= 10"),
    (["batch_size=x"], "key 'batch_size': Value 'x'"),
    (["reward_candidates=all"], "key 'reward_candidates' must be one of ['anchor', 'candidate']"),
])
def test_viz_bad_input_names_what_is_wrong(tiny_run, tmp_path, capsys, args, says):
    out = tmp_path / "never"
    argv = ["viz", f"checkpoint={tiny_run}", f"out={out}", *args]
    assert main(argv) == 1
    assert says in capsys.readouterr().err
    assert not out.exists()
