"""The metric cache: the anchor vocabulary's collector rows in a torchrl storage (contents against
the scorer, the storage and a replay buffer over it), atomicity, resumption after an
interruption, older formats, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from idol_rl.cli import main
from idol_rl.collectors.metric_cache import MetricCacheError, build_metric_cache, default_cache_dir, load_metric_cache
from idol_rl.data.dataset import save_scenes
from idol_rl.sim import PDMScorer
from tests.sim.builders import random_plans, random_scene, stack_scenes
from tests.sim.test_scorer_traffic import busy_scenes as traffic_scenes
from tests.sim.test_scorer_traffic import candidates as traffic_candidates


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    rng = np.random.default_rng(5)
    scenes = stack_scenes([random_scene(rng, i) for i in range(5)])
    save_scenes(scenes, root / "ds", {"world": "test", "split": "train"})
    torch.save(random_plans(rng, 6, 8.0), root / "anchors.pt")
    return root / "ds", root / "anchors.pt"


class CountingScorer(PDMScorer):
    """Counts the scenes it scores; raises KeyboardInterrupt on call number ``fail_at``."""

    def __init__(self, *a, fail_at: int | None = None, **kw):
        super().__init__(*a, **kw)
        self.fail_at, self.calls, self.scene_ids = fail_at, 0, []

    def __call__(self, scenes, trajectories, **kw):
        self.calls += 1
        if self.calls == self.fail_at:
            raise KeyboardInterrupt
        self.scene_ids += scenes["meta", "scene_id"].tolist()
        return super().__call__(scenes, trajectories, **kw)


def test_interrupted_cache_resumes_without_rescoring(dataset, tmp_path):
    ds, anchors = dataset
    reference = build_metric_cache(ds, anchors, version="v1", batch_size=2, out=tmp_path / "full")
    out = tmp_path / "resumed"
    first = CountingScorer("v1", fail_at=2)
    with pytest.raises(KeyboardInterrupt):
        build_metric_cache(ds, anchors, batch_size=2, out=out, scorer=first)
    assert not out.exists()  # nothing under the final name until complete
    with pytest.raises(MetricCacheError, match="interrupted build"):
        load_metric_cache(out)
    second = CountingScorer("v1")
    build_metric_cache(ds, anchors, batch_size=2, out=out, scorer=second)
    assert first.scene_ids == [0, 1]
    assert second.scene_ids == [2, 3, 4]  # continues where it stopped, no scene twice
    got, want = load_metric_cache(out), load_metric_cache(reference)
    assert got.batch_size == torch.Size([5])
    for key in ("nc", "dac", "ep", "ttc", "comfort", "score", "progress"):
        assert torch.equal(got["candidates", key], want["candidates", key]), key


def test_cache_matches_the_scorer_and_refuses_foreign_partials(dataset, tmp_path):
    ds, anchors = dataset
    out = build_metric_cache(ds, anchors, version="v2", batch_size=3, out=tmp_path / "c")
    td = load_metric_cache(out)
    from idol_rl.data.dataset import load_scenes

    scenes = load_scenes(ds)[:2].clone()
    k_anchors = torch.load(anchors, weights_only=True)
    direct = PDMScorer("v2")(scenes, k_anchors[None].expand(2, -1, -1, -1))
    assert td["candidates", "nc"].shape == (5, 6)
    torch.testing.assert_close(td["candidates", "score"][:2], direct["epdms"])
    torch.testing.assert_close(td["candidates", "lk"][:2], direct["lk"])
    with pytest.raises(FileExistsError):
        build_metric_cache(ds, anchors, version="v2", out=out)
    # an interrupted cache of other anchors is not silently continued
    other = tmp_path / "other.pt"
    torch.save(k_anchors + 1.0, other)
    with pytest.raises(KeyboardInterrupt):
        build_metric_cache(ds, anchors, batch_size=2, out=tmp_path / "x", scorer=CountingScorer("v2", fail_at=2))
    with pytest.raises(MetricCacheError, match=r"other inputs \(differing: \['anchors_file', 'anchors_sha256'\]\)"):
        build_metric_cache(ds, other, batch_size=2, out=tmp_path / "x")


def batches(n: int, size: int) -> list[torch.Tensor]:
    return [torch.arange(a, min(a + size, n)) for a in range(0, n, size)]


def test_the_cache_is_the_collectors_rows_in_a_torchrl_storage(dataset, tmp_path):
    """Every row is what CandidateCollector yields for the anchor vocabulary, and its labels are
    the scorer's, bit for bit, scored in the same batches (the build's shards); the folder is a
    torchrl storage dump of the rows without their trajectories (the vocabulary, stored once),
    and a replay buffer sampling it in place gives the scorer's labels and the anchors."""
    from tensordict import MemoryMappedTensor, TensorDict
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer, TensorStorage
    from torchrl.data.replay_buffers import RandomSampler

    from idol_rl.collectors import AnchorVocabularyPolicy, CandidateCollector, make_replay_buffer, nearest_candidate
    from idol_rl.collectors.candidate import CANDIDATES_KEY
    from idol_rl.collectors.metric_cache import ANCHORS, ROWS, metric_cache_storage
    from idol_rl.data.dataset import load_scenes

    ds, anchors = dataset
    out = build_metric_cache(ds, anchors, version="v2", batch_size=2, out=tmp_path / "c")
    rows = load_metric_cache(out, verify=True)
    scenes, vocabulary = load_scenes(ds), torch.load(anchors, weights_only=True)  # [5], [6, 8, 3]
    scorer = PDMScorer("v2")
    metrics = [*scorer.metric_keys, "score", "progress"]
    want = {("scene_index",): (torch.int64, (5,)), ("expert", "trajectory"): (torch.float32, (5, 8, 3)),
            ("plan", "future_index"): (torch.int64, (5,)), ("candidates", "trajectory"): (torch.float32, (5, 6, 8, 3)),
            ("candidates", "label_valid"): (torch.bool, (5, 6)), **{("candidates", m): (torch.float32, (5, 6)) for m in metrics}}
    got = {(k,) if isinstance(k, str) else k: (v.dtype, tuple(v.shape)) for k, v in rows.items(True, True)}
    assert got == want
    # the labels: the scorer called directly on the batches of the build, bit for bit
    for idx in batches(5, 2):
        direct = scorer(scenes[idx].to_tensordict(), vocabulary[None].expand(len(idx), -1, -1, -1))
        for m in metrics:
            assert torch.equal(rows["candidates", m][idx], direct["epdms" if m == "score" else m]), m
    assert torch.equal(rows["scene_index"], torch.arange(5))
    assert torch.equal(rows["expert", "trajectory"], scenes["expert", "trajectory"])
    assert torch.equal(rows["candidates", "trajectory"], vocabulary[None].expand(5, -1, -1, -1))
    # the vocabulary is on disk once, beside rows without it; the loaded rows' trajectories are
    # a view of that one [6, 8, 3] tensor (no copy), the other entries stay memory-mapped
    stored = TensorDict.load_memmap(out / ROWS)
    assert CANDIDATES_KEY not in stored.keys(True)
    assert [p.parent.name for p in (out / ROWS).rglob("trajectory.memmap")] == ["expert"]
    assert torch.equal(torch.load(out / ANCHORS, weights_only=True), vocabulary)
    trajectory = rows["candidates", "trajectory"]  # [5, 6, 8, 3]
    assert trajectory.stride(0) == 0 and trajectory.untyped_storage().nbytes() == vocabulary.numel() * 4
    assert all(trajectory[i].data_ptr() == trajectory[0].data_ptr() for i in range(5))
    assert set(rows.keys(True, True)) == set(stored.keys(True, True)) | {CANDIDATES_KEY}
    assert all(isinstance(rows[key], MemoryMappedTensor) for key in stored.keys(True, True))
    assert torch.equal(rows["plan", "future_index"], nearest_candidate(scenes["expert", "trajectory"], vocabulary))
    assert bool(rows["candidates", "label_valid"].all())
    # ... and every entry is the collector's, run over the dataset in order
    collector = CandidateCollector(scenes, AnchorVocabularyPolicy(vocabulary), scorer, batch_size=2, shuffle=False,
                                   total_scenes=5, extra_labels=("progress",))
    collected = torch.cat(list(collector))
    assert set(collected.keys(True, True)) == set(rows.keys(True, True))
    for key in collected.keys(True, True):
        assert torch.equal(collected[key], rows[key]), key
    # a torchrl storage on disk: torchrl's own loader reads the same rows
    assert json.loads((out / ROWS / "storage_metadata.json").read_text())["len"] == 5
    storage = LazyMemmapStorage(5)
    storage.loads(out / ROWS)
    assert (storage.get(slice(None)) == rows.exclude(CANDIDATES_KEY)).all()
    # a replay buffer over the cache's storage samples the scorer's labels of the sampled scenes
    in_place = metric_cache_storage(out)
    assert isinstance(in_place, TensorStorage) and len(in_place) == 5
    torch.manual_seed(0)
    rb = TensorDictReplayBuffer(storage=in_place, sampler=RandomSampler(), batch_size=16)
    sample = rb.sample()
    assert torch.equal(sample["index"], sample["scene_index"]) and len(set(sample["scene_index"].tolist())) > 1
    # and so does the pretraining buffer extended with the rows (a copy in its own memmap storage)
    buffer = make_replay_buffer({"storage": "memmap", "capacity": 5, "sampler": "uniform", "alpha": 0.6, "beta": 0.4,
                                 "batch_size": 16, "dir": None}, run_dir=tmp_path / "run")
    buffer.extend(rows)
    for batch in (sample, buffer.sample()):
        idx = batch["scene_index"]
        direct = scorer(scenes[idx].to_tensordict(), vocabulary[None].expand(len(idx), -1, -1, -1))
        for m in scorer.metric_keys:
            torch.testing.assert_close(batch["candidates", m], direct[m], rtol=0, atol=1e-6)
        assert torch.equal(batch["candidates", "score"], rows["candidates", "score"][idx])
        assert torch.equal(batch["candidates", "trajectory"], vocabulary[None].expand(len(idx), -1, -1, -1))
        assert torch.equal(batch["plan", "future_index"], rows["plan", "future_index"][idx])
    # the rows are mapped copy-on-write: an in-place edit never reaches the cache
    rows["candidates", "score"][0, 0] = 42.0
    assert float(load_metric_cache(out, verify=True)["candidates", "score"][0, 0]) != 42.0
    assert isinstance(TensorDict.load_memmap(out / ROWS), TensorDict)


def test_a_cache_of_the_older_format_is_refused_naming_it_and_replaced_by_a_rebuild(dataset, tmp_path):
    """A format-2 cache (labels.npy [N, K, M]) is not read: the load names its folder and says to
    rebuild; overwrite=true replaces it; rows that do not fit meta.json are refused by key."""
    from idol_rl.collectors.metric_cache import cache_outdated

    ds, anchors = dataset
    out = tmp_path / "old"
    out.mkdir()
    np.save(out / "labels.npy", np.zeros((5, 6, 8), np.float32))
    np.save(out / "done.npy", np.ones(5, np.uint8))
    from idol_rl.data.dataset import write_manifest

    write_manifest(out, {"format_version": 2, "version": "v1", "rules": 1, "num_scenes": 5, "num_anchors": 6}, ["labels.npy", "done.npy"],
                   name="meta.json")
    assert cache_outdated(out) == "is of format 2, this idol-rl reads format 3"
    with pytest.raises(MetricCacheError, match=rf"format_version 2, this idol-rl reads 3; '{out}' is a metric cache of an older "
                                               r"idol-rl .* rebuild it \(`idol-rl cache ... overwrite=true`\)"):
        load_metric_cache(out)
    with pytest.raises(FileExistsError, match="overwrite=true"):
        build_metric_cache(ds, anchors, version="v1", batch_size=5, out=out)
    build_metric_cache(ds, anchors, version="v1", batch_size=5, out=out, overwrite=True)
    assert cache_outdated(out) is None and sorted(p.name for p in out.iterdir()) == ["anchors.pt", "meta.json", "rows"]
    assert load_metric_cache(out)["candidates", "score"].shape == (5, 6)
    meta = json.loads((out / "meta.json").read_text())
    (out / "meta.json").write_text(json.dumps({**meta, "num_anchors": 7}))
    with pytest.raises(MetricCacheError, match=r"\('candidates', 'label_valid'\) is torch.bool \[5, 6\], expected "
                                               r"torch.bool \[5, 7\]"):
        load_metric_cache(out)


def test_the_anchors_file_is_checked_on_load(dataset, tmp_path):
    """anchors.pt (the rows' trajectories) is refused, naming it, when it is truncated, when its
    content changed (its SHA-256 with verify=true, the anchors' anchors_sha256 always) or when it
    is not the [K, 8, 3] float32 tensor; a format-3 cache of before anchors.pt (the anchors in
    every row, no anchors.pt in its table) is outdated: pretrain rebuilds it, a load refuses it."""
    from idol_rl.collectors.metric_cache import ANCHORS, META, cache_outdated
    from idol_rl.data.dataset import write_manifest

    ds, anchors = dataset
    out = build_metric_cache(ds, anchors, version="v1", batch_size=5, out=tmp_path / "c")
    file, vocabulary = out / ANCHORS, torch.load(anchors, weights_only=True)
    original = file.read_bytes()
    torch.save(vocabulary.flip(0).contiguous(), file)  # other anchors, the same size
    assert file.stat().st_size == len(original)
    with pytest.raises(MetricCacheError, match=rf"'{file}': SHA-256 .* differs"):
        load_metric_cache(out, verify=True)
    with pytest.raises(MetricCacheError, match=rf"'{file}': the anchors' SHA-256 .* differs from the anchors_sha256"):
        load_metric_cache(out)
    torch.save(vocabulary[:, :, :2].contiguous(), file)  # not [K, 8, 3], listed at its size
    meta = json.loads((out / META).read_text())
    meta.pop("files")
    write_manifest(out, meta, [ANCHORS, "rows"], name=META)
    with pytest.raises(MetricCacheError, match=rf"'{file}' holds torch.float32 \[6, 8, 2\], expected torch.float32 \[6, 8, 3\]"):
        load_metric_cache(out)
    file.write_bytes(original[:100])
    with pytest.raises(MetricCacheError, match=rf"'{file}' is 100 bytes"):
        load_metric_cache(out)
    file.unlink()
    with pytest.raises(MetricCacheError, match=rf"'{file}' is missing"):
        load_metric_cache(out)
    write_manifest(out, meta, ["rows"], name=META)  # as a cache of before anchors.pt lists its files
    assert cache_outdated(out) == "stores the anchors in every row (an early format 3), this idol-rl once (anchors.pt)"
    with pytest.raises(MetricCacheError, match=rf"'{out}' stores the anchors in every row .* rebuild it"):
        load_metric_cache(out)


class NaNScorer(PDMScorer):
    """Scores scene ``victim``'s NC as NaN."""

    def __init__(self, *a, victim: int, **kw):
        super().__init__(*a, **kw)
        self.victim = victim

    def __call__(self, scenes, trajectories, **kw):
        out = super().__call__(scenes, trajectories, **kw)
        hit = scenes["meta", "scene_id"] == self.victim
        out["nc"][hit] = float("nan")
        return out


def test_non_finite_labels_are_refused_naming_the_entry_and_scene(dataset, tmp_path):
    ds, anchors = dataset
    with pytest.raises(MetricCacheError, match=r"non-finite \('candidates', 'nc'\) for scenes \[3\]: refusing to cache them"):
        build_metric_cache(ds, anchors, batch_size=2, out=tmp_path / "c", scorer=NaNScorer("v1", victim=3))
    assert not (tmp_path / "c").exists()


def test_cli_cache(dataset, capsys):
    ds, anchors = dataset
    assert main(["cache", f"dataset={ds}", f"anchors={anchors}", "version=v1", "batch_size=5", "progress=false"]) == 0
    text = capsys.readouterr().out
    assert "5 scenes x 6 anchors" in text and "| pdms |" in text
    assert load_metric_cache(default_cache_dir(ds, anchors, "v1"))["candidates", "comfort"].shape == (5, 6)
    assert main(["cache", f"dataset={ds}", f"anchors={anchors}", "no_such_key=1"]) == 2


def test_cache_of_other_scorer_rules_is_refused_until_rebuilt(dataset, tmp_path):
    """Labels scored under older rules (before SCORER_RULES was bumped, or before it was
    recorded) are not read as today's: the load names both revisions; a rebuild replaces them."""
    import json

    from idol_rl.collectors.metric_cache import META, cache_rules
    from idol_rl.sim.scorer import SCORER_RULES

    ds, anchors = dataset
    out = build_metric_cache(ds, anchors, version="v1", batch_size=5, out=tmp_path / "c")
    want = load_metric_cache(out)["candidates", "score"].clone()
    assert cache_rules(out) == SCORER_RULES
    meta = json.loads((out / META).read_text())
    meta.pop("rules")  # a cache written before the rules were recorded
    (out / META).write_text(json.dumps(meta))
    assert cache_rules(out) == 1
    with pytest.raises(MetricCacheError, match=f"scorer rules 1, this idol-rl scores under rules {SCORER_RULES}"):
        load_metric_cache(out)
    build_metric_cache(ds, anchors, version="v1", batch_size=5, out=out, overwrite=True)
    assert torch.equal(load_metric_cache(out)["candidates", "score"], want)


def test_cache_records_the_traffic_and_refuses_the_other(tmp_path):
    from idol_rl.collectors.metric_cache import (
        META,
        MetricCacheError,
        build_metric_cache,
        cache_traffic,
        default_cache_dir,
        load_metric_cache,
    )
    from idol_rl.data.dataset import save_scenes

    scenes = traffic_scenes()
    save_scenes(scenes, tmp_path / "ds", {"world": "test", "split": "train"})
    torch.save(traffic_candidates()[0], tmp_path / "anchors.pt")
    ds, anchors = tmp_path / "ds", tmp_path / "anchors.pt"
    log = build_metric_cache(ds, anchors, version="v2", batch_size=2)
    reactive = build_metric_cache(ds, anchors, version="v2", traffic="reactive", batch_size=2)
    assert log == default_cache_dir(ds, anchors, "v2") and reactive == default_cache_dir(ds, anchors, "v2", "reactive") != log
    assert cache_traffic(log) == "log" and cache_traffic(reactive) == "reactive"
    assert json.loads((reactive / META).read_text())["traffic_config"]["headway_time"] == 1.5
    direct = PDMScorer("v2", traffic="reactive")(scenes, traffic_candidates())
    torch.testing.assert_close(load_metric_cache(reactive, traffic="reactive")["candidates", "score"], direct["epdms"])
    with pytest.raises(MetricCacheError, match="scored against reactive traffic, this run scores against log traffic"):
        load_metric_cache(reactive, traffic="log")
    with pytest.raises(MetricCacheError, match="scored against log traffic, this run scores against reactive traffic"):
        load_metric_cache(log, traffic="reactive")
    # A cache written before the traffic was recorded replayed the log.
    meta = json.loads((log / META).read_text())
    meta.pop("traffic")
    (log / META).write_text(json.dumps(meta))
    assert cache_traffic(log) == "log"
    load_metric_cache(log, traffic="log")
    with pytest.raises(ValueError, match="reactive traffic is a NAVSIM v2 feature"):
        build_metric_cache(ds, anchors, version="v1", traffic="reactive")


def test_cli_cache_traffic(tmp_path, capsys):
    from idol_rl.cli import main
    from idol_rl.collectors.metric_cache import cache_traffic, default_cache_dir
    from idol_rl.data.dataset import save_scenes

    save_scenes(traffic_scenes(), tmp_path / "ds", {"world": "test", "split": "train"})
    torch.save(traffic_candidates()[0], tmp_path / "anchors.pt")
    args = ["cache", f"dataset={tmp_path / 'ds'}", f"anchors={tmp_path / 'anchors.pt'}", "version=v2", "progress=false"]
    assert main(args + ["traffic=reactive"]) == 0
    assert "reactive traffic" in capsys.readouterr().out
    assert cache_traffic(default_cache_dir(tmp_path / "ds", tmp_path / "anchors.pt", "v2", "reactive")) == "reactive"
    assert main(args + ["traffic=idm"]) == 1
    assert "key 'traffic' must be one of ['log', 'reactive'], got 'idm'" in capsys.readouterr().err
