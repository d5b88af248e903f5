"""Load a `deformpam sessions export ... --format lerobot` dataset with LeRobot itself (`LeRobotDataset`).

Run by scripts/check_lerobot_itself.sh inside the throw-away virtual environment it builds (lerobot 0.4.4,
torch 2.13.0, and only what `lerobot.datasets.lerobot_dataset` imports); it imports nothing of deformpam.
Offline: the wrapper sets HF_HUB_OFFLINE=1, and the dataset's folder must come back unchanged (LeRobot
falls back to downloading from the hub when a local file is missing: that must not happen).

    python scripts/check_lerobot_itself.py DATASET_DIR [--torchvision-standin] [--expect-labels] [--json OUT]

--torchvision-standin puts a stand-in `torchvision` module in sys.modules before lerobot is imported:
lerobot.datasets imports torchvision at module level (for image features and video decoding, which an
export without camera frames has none of), and no torchvision build on PyPI loads beside torch 2.13.0+cpu (the wrapper tries the
real one first). Every attribute asked of the stand-in is recorded, and the check fails if any was: the
stand-in only makes the imports succeed, it never stands in for a call.

Checks: LeRobotDataset(repo_id, root=DIR) loads without touching the hub; its frame, episode and task
counts equal meta/info.json's; its features are info.json's; every frame's every feature has info.json's
shape (LeRobot's 0-d for shape (1,)) and torch dtype, and equals a plain pyarrow read of the parquet
files; the task string comes back; the stats load; a torch DataLoader batches it; delta_timestamps
respects the episode boundaries of meta/episodes (clamped and padded at each episode's ends); a
one-episode subset loads only that episode; `dataset_to_policy_features` takes as policy inputs exactly
the `observation*` and `action*` features. An export with the video feature (sessions recorded with
the step loop's record_frames) has its video keys checked against info.json and each decoded frame's shape (3, H, W)
float32; decoding needs the real torchvision (or torchcodec): with the stand-in such an export is refused. --expect-labels (a fresh export of a guided and a ranking
session) also requires a frame with candidates, one with a ranking and one with a0 and auxiliary actions.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import json
import sys
import time
import types
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

STANDIN_USED: list[str] = []


def install_torchvision_standin() -> None:
    """Register `torchvision` and `torchvision.transforms` as empty modules that record every attribute asked."""

    def module(name: str) -> types.ModuleType:
        mod = types.ModuleType(name, "deformpam's stand-in for torchvision (scripts/check_lerobot_itself.py)")
        mod.__spec__ = importlib.machinery.ModuleSpec(name, None, is_package=True)
        mod.__path__ = []

        def getattr_(attr: str):
            if attr.startswith("__"):
                raise AttributeError(attr)
            STANDIN_USED.append(f"{name}.{attr}")
            raise AttributeError(f"{name}.{attr}: torchvision is a stand-in in this check (not installed)")

        mod.__getattr__ = getattr_
        sys.modules[name] = mod
        return mod

    tv = module("torchvision")
    tv.__version__ = "0+standin"
    tv.transforms = module("torchvision.transforms")


def file_listing(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in sorted(root.rglob("*")) if p.is_file()}


def pyarrow_values(table: pa.Table, name: str, shape: tuple[int, ...]) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if shape != (1,):
        for _ in shape:
            col = col.flatten()
    return col.to_numpy(zero_copy_only=False).reshape(len(table), *shape)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--torchvision-standin", action="store_true")
    ap.add_argument("--expect-labels", action="store_true")
    ap.add_argument("--json", type=Path, help="write the summary here too")
    args = ap.parse_args()
    root = args.root.resolve()
    if args.torchvision_standin:
        install_torchvision_standin()

    t0 = time.perf_counter()
    import torch
    from lerobot import __version__ as lerobot_version
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import dataset_to_policy_features

    t_import = time.perf_counter() - t0

    info = json.loads((root / "meta/info.json").read_text())
    feats = info["features"]
    fps = info["fps"]
    before = file_listing(root)
    torch_dtype = {"float32": torch.float32, "int64": torch.int64, "bool": torch.bool}

    t0 = time.perf_counter()
    ds = LeRobotDataset("deformpam/export", root=root)
    t_load = time.perf_counter() - t0

    assert len(ds) == ds.num_frames == info["total_frames"], (len(ds), ds.num_frames, info["total_frames"])
    assert ds.num_episodes == info["total_episodes"], (ds.num_episodes, info["total_episodes"])
    assert ds.meta.total_tasks == info["total_tasks"] == len(ds.meta.tasks)
    assert ds.fps == fps
    assert set(ds.features) == set(feats), set(ds.features) ^ set(feats)
    video = {k for k, ft in feats.items() if ft["dtype"] == "video"}
    assert set(ds.meta.video_keys) == set(ds.meta.camera_keys) == video, (ds.meta.video_keys, video)
    if video and args.torchvision_standin:
        print(f"check: the export has video ({', '.join(sorted(video))}): decoding it needs the real torchvision "
              "(or torchcodec), not the stand-in", file=sys.stderr)
        return 2
    video_shape = {k: (feats[k]["shape"][2], feats[k]["shape"][0], feats[k]["shape"][1]) for k in video}  # CHW
    feats_all, feats = feats, {k: ft for k, ft in feats.items() if k not in video}  # the parquet features

    paths = sorted((root / "data").glob("*/*.parquet"))
    table = pa.concat_tables([pq.read_table(p) for p in paths])
    expected = {k: pyarrow_values(table, k, tuple(ft["shape"])) for k, ft in feats.items()}
    tasks = list(ds.meta.tasks.index)

    t0 = time.perf_counter()
    items = [ds[i] for i in range(len(ds))]
    t_iter = time.perf_counter() - t0
    for i, item in enumerate(items):
        for key, ft in feats.items():
            shape = tuple(ft["shape"])
            v = item[key]
            assert isinstance(v, torch.Tensor), (i, key, type(v))
            want_shape = () if shape == (1,) else shape
            assert tuple(v.shape) == want_shape, (i, key, tuple(v.shape), want_shape)
            assert v.dtype == torch_dtype[ft["dtype"]], (i, key, v.dtype, ft["dtype"])
            np.testing.assert_array_equal(v.numpy().reshape(shape), expected[key][i], err_msg=f"frame {i} {key}")
        for key, shape in video_shape.items():
            v = item[key]
            assert tuple(v.shape) == shape and v.dtype == torch.float32, (i, key, tuple(v.shape), v.dtype)
        assert item["task"] == tasks[int(item["task_index"])], (i, item["task"])

    eps = ds.meta.episodes
    lengths = [int(x) for x in eps["length"]]
    assert sum(lengths) == len(ds)
    ranges = [(int(a), int(b)) for a, b in zip(eps["dataset_from_index"], eps["dataset_to_index"], strict=True)]
    for e, (a, b) in enumerate(ranges):
        assert b - a == lengths[e]
        assert all(int(items[i]["episode_index"]) == e for i in range(a, b)), e
        assert bool(items[b - 1]["next.done"]) and not any(bool(items[i]["next.done"]) for i in range(a, b - 1))

    stats = ds.meta.stats
    stats_file = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(stats_file), set(stats) ^ set(stats_file)
    for key, s in stats_file.items():
        for name, value in s.items():
            np.testing.assert_allclose(np.asarray(stats[key][name]), np.asarray(value), err_msg=f"{key} {name}")

    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=min(2, len(ds)), shuffle=False, num_workers=0)))
    p = feats["observation.point_cloud"]["shape"]
    assert tuple(batch["observation.point_cloud"].shape) == (min(2, len(ds)), *p)
    assert len(batch["task"]) == min(2, len(ds))

    # delta_timestamps: one frame back for the cloud, one ahead for the action, clamped at episode ends.
    dt = 1.0 / fps
    dds = LeRobotDataset("deformpam/export", root=root, delta_timestamps={
        "observation.point_cloud": [-dt, 0.0], "action": [0.0, dt]})
    n_pad = 0
    for e, (a, b) in enumerate(ranges):
        for i in range(a, b):
            it = dds[i]
            prev, nxt = max(i - 1, a), min(i + 1, b - 1)
            np.testing.assert_array_equal(it["observation.point_cloud"][0].numpy(),
                                          expected["observation.point_cloud"][prev], err_msg=f"ep {e} frame {i}")
            np.testing.assert_array_equal(it["action"][1].numpy(), expected["action"][nxt], err_msg=f"ep {e} {i}")
            assert it["observation.point_cloud_is_pad"].tolist() == [i - 1 < a, False], (i, a)
            assert it["action_is_pad"].tolist() == [False, i + 1 >= b], (i, b)
            n_pad += int(i - 1 < a) + int(i + 1 >= b)

    last = info["total_episodes"] - 1
    sub = LeRobotDataset("deformpam/export", root=root, episodes=[last])
    assert len(sub) == lengths[last], (len(sub), lengths[last])
    assert all(int(sub[j]["episode_index"]) == last for j in range(len(sub)))

    policy = {k: f.type.name for k, f in dataset_to_policy_features(ds.meta.features).items()}
    inputs = {k for k in feats_all if k.startswith(("observation", "action"))}
    assert set(policy) == inputs, set(policy) ^ inputs

    counts = {
        "frames with candidates": sum(bool(it["candidates.mask"].any()) for it in items),
        "frames with a ranking": sum(bool(it["annotation.has_ranking"]) for it in items),
        "frames with a0": sum(bool(it["annotation.a0_mask"]) for it in items),
        "frames with auxiliary actions": sum(bool(it["annotation.auxiliary_mask"].any()) for it in items),
        "frames executed": sum(bool(it["decision.executed"]) for it in items),
    }
    if args.expect_labels:
        for what in ("frames with candidates", "frames with a ranking", "frames with a0",
                     "frames with auxiliary actions"):
            assert counts[what] > 0, (what, counts)

    after = file_listing(root)
    assert after == before, f"LeRobotDataset changed the dataset folder: {set(after) ^ set(before)}"
    assert not STANDIN_USED, f"LeRobot used torchvision, which is a stand-in here: {STANDIN_USED}"

    import av
    import datasets
    import huggingface_hub
    import pandas

    summary = {
        "lerobot": lerobot_version, "torch": torch.__version__,
        "torchvision": "stand-in (not installed)" if args.torchvision_standin else sys.modules["torchvision"].__version__,
        "datasets": datasets.__version__, "huggingface_hub": huggingface_hub.__version__,
        "pandas": pandas.__version__, "pyarrow": pa.__version__, "av": av.__version__,
        "frames": len(ds), "episodes": ds.num_episodes, "episode lengths": lengths, "tasks": tasks,
        "features": len(feats), "data files": len(paths),
        "point_cloud": list(items[0]["observation.point_cloud"].shape),
        "policy features": policy, **counts, "padded delta frames": n_pad,
        "import s": round(t_import, 2), "load s": round(t_load, 3), "getitem all s": round(t_iter, 3),
    }
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    print(f"ok: LeRobotDataset (lerobot {lerobot_version}, torch {torch.__version__}) loaded {len(ds)} frames in "
          f"{ds.num_episodes} episodes, every feature's shape, dtype and value as meta/info.json and the parquet "
          f"files say; delta_timestamps clamps at the episodes' ends; the folder is unchanged")
    return 0


if __name__ == "__main__":
    sys.exit(main())
