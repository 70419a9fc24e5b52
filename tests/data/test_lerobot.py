"""LeRobot v3.0 I/O: round trip from the expert recorder, LeRobot-written layouts, bad input."""

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pact_rl.data.lerobot import DatasetFormatError, LeRobotWriter, open_dataset
from pact_rl.data.record import collect, record_episode, restore_frame
from pact_rl.envs import make_dm_env


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "transfer_cube"
    report = collect("transfer_cube", out=root, episodes=2, seed=0, cameras=("top", "left_wrist"),
                     image_size=32, vcodec="libx264")
    return root, report


def test_collect_layout(recorded):
    root, report = recorded
    assert report.written == 2 and report.discarded == 0
    for rel in ("meta/info.json", "meta/tasks.parquet", "meta/stats.json",
                "meta/episodes/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet",
                "videos/observation.images.top/chunk-000/file-000.mp4",
                "videos/observation.images.left_wrist/chunk-000/file-000.mp4"):
        assert (root / rel).exists(), rel
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    assert info["total_episodes"] == 2 and info["features"]["action"]["shape"] == [14]
    cols = pq.read_table(root / "data/chunk-000/file-000.parquet").column_names
    for c in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index",
              "task_index", "next.reward", "next.done", "next.success", "sim.state"):
        assert c in cols
    assert not any(c.startswith("observation.images") for c in cols)  # videos live in mp4s
    assert "sim.action" not in cols  # without action noise the executed command is the action
    assert json.loads((root / "meta/pact_rl.json").read_text())["env"]["action_noise"] == 0.0
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)
    assert {"min", "max", "mean", "std", "count", "q01", "q99"} <= set(stats["action"])


def test_round_trip_matches_a_fresh_recording(recorded):
    root, _ = recorded
    ds = open_dataset(root)
    assert ds.num_episodes == 2 and ds.fps == 50 and ds.cameras == ["top", "left_wrist"]
    env = make_dm_env("transfer_cube", cameras=("top", "left_wrist"), image_size=32, seed=1)
    columns, videos, success = record_episode(env)
    assert success
    td = ds.episode(1)
    np.testing.assert_array_equal(td["action"].numpy(), columns["action"].astype(np.float32))
    np.testing.assert_array_equal(td["observation", "state"].numpy(),
                                  columns["observation.state"].astype(np.float32))
    img = td["observation", "image", "top"].permute(0, 2, 3, 1).numpy().astype(int)
    err = np.abs(img - videos["observation.images.top"].astype(int))
    assert err.mean() < 4.0  # lossy video codec
    assert td["episode"].unique().tolist() == [1]
    assert td["frame"].tolist() == list(range(len(td)))
    assert td["next", "success"][-1].item() and not td["next", "success"][0].item()
    assert len(set(td["language_instruction"])) == 1


def test_restore_frame_replays_recording(recorded):
    root, _ = recorded
    ds = open_dataset(root)
    cols = ds.episode_columns(0, decode_video=False)
    env, ts = restore_frame(ds, 0, 40)
    np.testing.assert_allclose(ts.observation["state"], cols["observation.state"][40], atol=1e-6)
    for k in range(40, 60):
        ts = env.step(cols["action"][k].astype(np.float64))
    np.testing.assert_allclose(ts.observation["state"], cols["observation.state"][60], atol=1e-4)


def test_dataset_info_cli(recorded, capsys):
    from pact_rl.cli import main

    root, _ = recorded
    assert main(["dataset", "info", str(root), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 2 and info["cameras"] == ["top", "left_wrist"]
    assert info["features"]["observation.images.top"]["shape"] == [32, 32, 3]


def test_collect_reports_discarded(tmp_path, monkeypatch):
    import pact_rl.data.record as rec

    real, calls = rec.record_episode, []

    def flaky(env, **noise):  # the first expert episode "fails"
        columns, videos, success = real(env, **noise)
        calls.append(env)
        return columns, videos, success and len(calls) > 1

    monkeypatch.setattr(rec, "record_episode", flaky)
    report = rec.collect("insertion", out=tmp_path / "d", episodes=1, seed=5, cameras=("top",),
                         image_size=16, vcodec="libx264")
    assert report.written == 1 and report.discarded == 1 and report.discarded_seeds == [5]
    assert open_dataset(tmp_path / "d").num_episodes == 1


def _lerobot_style_dataset(root, *, codebase_version="v3.0"):
    """A dataset laid out the way LeRobot's own tools write it after conversion/merging:
    variable-length list columns, pandas-indexed tasks, extra columns and keys we don't use."""
    w = LeRobotWriter(root, fps=10, features={
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["a", "b", "c"]},
        "action": {"dtype": "float32", "shape": [2], "names": {"motors": ["m0", "m1"]}},
        "observation.images.front": {"dtype": "video", "shape": [16, 16, 3],
                                     "names": ["height", "width", "channels"]},
    }, vcodec="libx264")
    rng = np.random.default_rng(0)
    for e, n in enumerate((7, 5)):
        w.add_episode({"observation.state": rng.normal(size=(n, 3)), "action": rng.normal(size=(n, 2))},
                      {"observation.images.front": rng.integers(0, 255, (n, 16, 16, 3), dtype=np.uint8)},
                      task=f"task {e}")
    w.finalize()
    data = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data)
    cols = {}
    for name in t.column_names:
        c = t.column(name).combine_chunks()
        cols[name] = c.cast(pa.list_(c.type.value_type)) if pa.types.is_fixed_size_list(c.type) else c
    pq.write_table(pa.table(cols), data)
    ep = root / "meta/episodes/chunk-000/file-000.parquet"
    et = pq.read_table(ep)
    pq.write_table(et.append_column("__index_level_0__", pa.array(range(et.num_rows))), ep)
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = codebase_version
    info["features"]["observation.images.front"]["info"].pop("is_depth_map")
    info["tools"] = []
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


def test_reads_lerobot_style_layout(tmp_path):
    ds = open_dataset(_lerobot_style_dataset(tmp_path / "lr"))
    assert ds.num_episodes == 2 and ds.num_frames == 12 and ds.tasks == ["task 0", "task 1"]
    td = ds.episode(1)
    assert td["action"].shape == (5, 2) and td["observation", "state"].shape == (5, 3)
    assert td["observation", "image", "front"].shape == (5, 3, 16, 16)
    assert td["language_instruction"][0] == "task 1"


@pytest.mark.parametrize("version,match", [("v2.1", "convert_dataset_v21_to_v30"),
                                           ("v4.0", "v3.x"), ("three", "codebase_version")])
def test_unsupported_version(tmp_path, version, match):
    root = _lerobot_style_dataset(tmp_path / "lr", codebase_version=version)
    with pytest.raises(DatasetFormatError, match=match):
        open_dataset(root)


def test_bad_files_name_the_file(tmp_path):
    src = _lerobot_style_dataset(tmp_path / "good")
    with pytest.raises(DatasetFormatError, match="info.json"):
        open_dataset(tmp_path / "nothing_here")

    root = tmp_path / "corrupt_parquet"
    shutil.copytree(src, root)
    data = root / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[:100])
    with pytest.raises(DatasetFormatError, match="file-000.parquet"):
        open_dataset(root).episode(0)

    root = tmp_path / "missing_video"
    shutil.copytree(src, root)
    (root / "videos/observation.images.front/chunk-000/file-000.mp4").unlink()
    with pytest.raises(DatasetFormatError, match="video file missing"):
        open_dataset(root).episode(1)

    root = tmp_path / "frame_counts"
    shutil.copytree(src, root)
    info = json.loads((root / "meta/info.json").read_text())
    info["total_frames"] = 99
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetFormatError, match="total_frames"):
        open_dataset(root)

    root = tmp_path / "short_video"
    shutil.copytree(src, root)
    ep = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(ep).to_pylist()
    rows[1]["length"] += 3
    pq.write_table(pa.Table.from_pylist(rows), ep)
    info = json.loads((root / "meta/info.json").read_text())
    info["total_frames"] += 3
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetFormatError, match="episode 1"):
        open_dataset(root).episode(1)


def test_writer_refuses_to_overwrite(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("precious")
    with pytest.raises(FileExistsError):
        LeRobotWriter(tmp_path / "x", fps=10, features={})
    assert (tmp_path / "x" / "keep.txt").read_text() == "precious"


def test_writer_checks_episode_shapes(tmp_path):
    w = LeRobotWriter(tmp_path / "w", fps=10, features={
        "action": {"dtype": "float32", "shape": [2], "names": None}})
    with pytest.raises(ValueError, match="action"):
        w.add_episode({"action": np.zeros((4, 3))}, {}, task="t")
    with pytest.raises(ValueError, match="columns"):
        w.add_episode({}, {}, task="t")
