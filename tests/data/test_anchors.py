"""Anchor vocabulary: k-means (determinism, known clusters), the anchor file (manifest,
atomic write, loader checks), the coverage report and `idol-rl anchors`."""

from __future__ import annotations

import pytest
import torch

from idol_rl.cli import main
from idol_rl.data import (
    AnchorError,
    anchor_coverage,
    build_anchors,
    kmeans,
    load_anchors,
    load_scenes,
    save_anchors,
    save_scenes,
)
from idol_rl.data.anchors import format_coverage, load_anchor_file


def _trajectory(kind: str, speed: float, jitter: float) -> torch.Tensor:
    """[8, 3] poses at 0.5 s of a simple manoeuvre, integrated at 0.1 s."""
    t = torch.arange(1, 41) * 0.1  # [40]
    s = torch.clamp(t / 4.0, 0, 1)
    ease = 3 * s**2 - 2 * s**3
    if kind == "standstill":
        return torch.zeros(8, 3) + jitter * torch.tensor([0.1, 0.05, 0.0])
    heading = {"left_turn": 1.2 * ease, "right_turn": -1.2 * ease}.get(kind, torch.zeros(40))
    x = torch.cumsum(speed * 0.1 * torch.cos(heading), 0)
    y = torch.cumsum(speed * 0.1 * torch.sin(heading), 0)
    if kind in ("lane_change_left", "lane_change_right"):
        y = y + (3.5 if kind == "lane_change_left" else -3.5) * ease
    y = y + jitter
    return torch.stack([x, y, heading], -1)[4::5]  # t = 0.5 .. 4.0 s


KINDS = ("straight", "standstill", "lane_change_left", "lane_change_right", "left_turn", "right_turn")


def _expert_set(n_per_kind: int = 12) -> torch.Tensor:
    out = []
    for kind in KINDS:
        for i in range(n_per_kind):
            speed = {"left_turn": 6.0, "right_turn": 6.0}.get(kind, 8.0 + i % 4)
            out.append(_trajectory(kind, speed, 0.05 * (i % 3 - 1)))
    return torch.stack(out)  # [6 n, 8, 3]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A train dataset of one generated scene repeated, with hand-made expert trajectories."""
    from idol_rl.worlds.highway import generate_scene

    traj = _expert_set()
    scenes = generate_scene(0, seed=2).expand(traj.shape[0]).clone()
    scenes["expert", "trajectory"] = traj
    scenes["meta", "scene_id"] = torch.arange(traj.shape[0])
    root = tmp_path_factory.mktemp("anchors")
    return save_scenes(scenes, root / "train", {"world": "highway", "split": "train", "seed": 2}), traj


def test_kmeans_finds_separated_clusters_and_is_deterministic():
    gen = torch.Generator().manual_seed(1)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    x = (centres[:, None] + 0.1 * torch.randn(4, 50, 2, generator=gen)).reshape(-1, 2)
    c, labels, inertia, iters = kmeans(x, 4, seed=0)
    found = sorted(map(tuple, c.round().tolist()))
    assert found == sorted(map(tuple, centres.tolist()))
    assert inertia == pytest.approx(float((x.double() - c[labels]).square().sum()))
    assert 1 <= iters <= 300
    again = kmeans(x, 4, seed=0)
    assert torch.equal(c, again[0]) and torch.equal(labels, again[1])
    with pytest.raises(ValueError, match="k=401 clusters need 1 <= k <= N=200"):
        kmeans(x, 401)
    with pytest.raises(ValueError, match=r"shape \[N, D\], got \[200\]"):
        kmeans(x[:, 0], 2)


def test_kmeans_copes_with_duplicate_points():
    x = torch.zeros(10, 3)
    x[5:] = 1.0
    c, labels, inertia, _ = kmeans(x, 4, seed=3)
    assert c.shape == (4, 3) and inertia == pytest.approx(0.0) and torch.isfinite(c).all()


def test_anchors_deterministic_by_seed_and_manifest(dataset):
    path, traj = dataset
    a1, m1 = build_anchors(path, 12, seed=7)
    a2, m2 = build_anchors(path, 12, seed=7)
    assert a1.shape == (12, 8, 3) and a1.dtype == torch.float32
    assert torch.equal(a1, a2) and m1 == m2
    a3, _ = build_anchors(path, 12, seed=8, n_init=3)
    assert a3.shape == (12, 8, 3)
    assert m1["source"] == {"path": str(path), "world": "highway", "world_version": None, "split": "train", "seed": 2, "num_scenes": 72}
    assert m1["k"] == 12 and m1["seed"] == 7 and m1["inertia"] > 0
    assert m1["coverage"]["num_trajectories"] == 72


def test_coverage_numbers(dataset):
    path, traj = dataset
    anchors, manifest = build_anchors(path, 12, seed=0)
    cov = manifest["coverage"]
    assert cov["experts_of_kind"] == {k: 12 for k in KINDS if k != "straight"}
    assert all(cov["represented"].values()), cov["represented"]  # 6 well-separated manoeuvres, 12 anchors
    assert cov["within_1m"] <= cov["within_2m"] and cov["within_1m_max_pose"] <= cov["within_2m_max_pose"]
    assert cov["within_1m"] <= cov["within_1m_max_pose"]  # the max xy error never exceeds the 24-D distance
    exact = anchor_coverage(traj, traj)  # every trajectory its own anchor
    assert exact["within_1m"] == 1.0 and exact["within_1m_max_pose"] == 1.0 and exact["mean_nearest_distance"] == 0.0
    one = anchor_coverage(torch.zeros(1, 8, 3), traj)  # a single standstill anchor
    assert one["represented"] == {"standstill": True, "lane_change_left": False, "lane_change_right": False,
                                  "left_turn": False, "right_turn": False}
    assert one["within_1m"] == pytest.approx(12 / 72)  # the standstill experts only
    assert "| standstill | yes |" in format_coverage(one) and "| left_turn | NO |" in format_coverage(one)
    with pytest.raises(ValueError, match=r"anchors: expected shape \[N, 8, 3\]"):
        anchor_coverage(torch.zeros(4, 24), traj)


def test_file_round_trip_and_loader_errors(dataset, tmp_path):
    path, _ = dataset
    anchors, manifest = build_anchors(path, 6, seed=0)
    file = save_anchors(tmp_path / "a" / "vocab.pt", anchors, manifest)
    assert [p.name for p in file.parent.iterdir()] == ["vocab.pt"]  # no temporary left behind
    assert torch.equal(load_anchors(file), anchors) and torch.equal(load_anchors(file, k=6), anchors)
    assert load_anchor_file(file)[1] == manifest
    with pytest.raises(AnchorError, match=r"vocab.pt' holds K=6 anchors, 256 were asked for"):
        load_anchors(file, k=256)
    with pytest.raises(FileExistsError, match="overwrite=true"):
        save_anchors(file, anchors, manifest)
    with pytest.raises(AnchorError, match="missing.pt' does not exist"):
        load_anchors(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"anchors": anchors}, bad)
    with pytest.raises(AnchorError, match="bad.pt' is not an anchor file"):
        load_anchors(bad)
    torch.save({"anchors": anchors.double(), "manifest": manifest}, bad)
    with pytest.raises(AnchorError, match="bad.pt': anchors must be a float32 tensor"):
        load_anchors(bad)
    torch.save({"anchors": anchors[:, :4], "manifest": manifest}, bad)
    with pytest.raises(AnchorError, match=r"bad.pt': anchors: expected shape \[K=6, 8, 3\] .*, got \[6, 4, 3\]"):
        load_anchors(bad)
    torch.save({"anchors": anchors, "manifest": {**manifest, "format_version": 99}}, bad)
    with pytest.raises(AnchorError, match="format_version 99"):
        load_anchors(bad)
    bad.write_text("not a checkpoint")
    with pytest.raises(AnchorError, match="bad.pt' is not an anchor file"):
        load_anchors(bad)
    with pytest.raises(ValueError, match=r"expected shape \[N, 8, 3\]"):
        save_anchors(tmp_path / "x.pt", torch.zeros(3, 24), manifest)


def test_only_the_train_split_and_enough_trajectories(dataset, tmp_path):
    path, _ = dataset
    val = save_scenes(load_scenes(path)[:4].to_tensordict(), tmp_path / "val", {"world": "highway", "split": "val", "seed": 2})
    with pytest.raises(ValueError, match="split 'val'"):
        build_anchors(val, 2)
    with pytest.raises(ValueError, match="k=100 anchors need at least 100 expert trajectories"):
        build_anchors(path, 100)


def test_anchors_command(dataset, tmp_path, capsys):
    path, _ = dataset
    out = tmp_path / "cli" / "k8.pt"
    assert main(["anchors", f"dataset={path}", "k=8", "seed=1", f"out={out}"]) == 0
    text = capsys.readouterr().out
    assert "24-D Euclidean" in text and "k=8 seed=1" in text and f"wrote {out}" in text
    assert load_anchors(out, k=8).shape == (8, 8, 3)
    a, _ = build_anchors(path, 8, seed=1)
    assert torch.equal(load_anchors(out), a)  # the command builds what the function builds
    assert main(["anchors", f"dataset={path}", "k=8", f"out={out}"]) == 1  # an existing file is kept
    assert "exists; pass overwrite=true" in capsys.readouterr().err
    assert torch.equal(load_anchors(out), a)
    assert main(["anchors", f"dataset={path}", "k=8", f"out={out}", "overwrite=true", "seed=2"]) == 0
    assert load_anchor_file(out)[1]["seed"] == 2
    assert main(["anchors", f"dataset={path}", "kk=8"]) == 2
    # held-out coverage of another dataset
    held = tmp_path / "val"
    scenes = load_scenes(path)[:12].to_tensordict()
    save_scenes(scenes, held, {"world": "highway", "split": "val", "seed": 9})
    out2 = tmp_path / "cli" / "k8_eval.pt"
    assert main(["anchors", f"dataset={path}", "k=8", "seed=1", f"out={out2}", f"eval_dataset={held}"]) == 0
    text = capsys.readouterr().out
    assert "held-out trajectories" in text and "split val" in text
    ev = load_anchor_file(out2)[1]["coverage_eval"]
    assert ev["split"] == "val" and ev["num_trajectories"] == 12
    assert ev["within_2m"] == anchor_coverage(a, scenes["expert", "trajectory"])["within_2m"]
