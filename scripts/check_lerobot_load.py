"""Load a `deformpam sessions export ... --format lerobot` dataset the way LeRobot v3.0 does, outside deformpam.

Not part of the test suite: it needs Hugging Face ``datasets`` and ``pandas``, which deformpam does not
depend on. Run it in a separate virtual environment:

    python -m venv /tmp/lrcheck && /tmp/lrcheck/bin/pip install pyarrow datasets pandas
    /tmp/lrcheck/bin/python scripts/check_lerobot_load.py DATASET_DIR

It builds the ``datasets.Features`` from meta/info.json as LeRobot does (Value for shape (1,), a
fixed-length List for (n,), Array2D / Array3D), loads every data file with
``Dataset.from_parquet(paths, features=...)``, checks the row count and every feature's shape, compares
every value with a plain pyarrow read, loads the episodes, and reads meta/tasks.parquet with pandas
(the task strings must come back as its index, which LeRobot looks tasks up by).

scripts/check_lerobot_itself.sh loads an export with LeRobot's own ``LeRobotDataset`` instead.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import datasets
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq


def hf_features(info: dict) -> datasets.Features:
    out = {}
    for key, ft in info["features"].items():
        shape, dtype = tuple(ft["shape"]), ft["dtype"]
        if dtype in ("video", "image"):
            continue
        if shape == (1,):
            out[key] = datasets.Value(dtype)
        elif len(shape) == 1:
            lst = getattr(datasets, "List", None)  # datasets >= 4; Sequence before
            out[key] = (lst(datasets.Value(dtype), length=shape[0]) if lst
                        else datasets.Sequence(datasets.Value(dtype), length=shape[0]))
        else:
            out[key] = {2: datasets.Array2D, 3: datasets.Array3D}[len(shape)](shape=shape, dtype=dtype)
    return datasets.Features(out)


def pyarrow_values(table: pa.Table, name: str, shape: tuple[int, ...]) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if shape != (1,):
        for _ in shape:
            col = col.flatten()
    return col.to_numpy(zero_copy_only=False).reshape(len(table), *shape)


def main(root: Path) -> int:
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0", info["codebase_version"]
    paths = sorted(str(p) for p in (root / "data").glob("*/*.parquet"))
    ds = datasets.Dataset.from_parquet(paths, features=hf_features(info)).with_format("numpy")
    assert len(ds) == info["total_frames"], (len(ds), info["total_frames"])
    table = pa.concat_tables([pq.read_table(p) for p in paths])
    for key, ft in info["features"].items():
        shape = tuple(ft["shape"])
        got = np.stack([np.asarray(ds[i][key]).reshape(shape) for i in range(len(ds))])
        np.testing.assert_array_equal(got, pyarrow_values(table, key, shape), err_msg=key)
    eps = datasets.Dataset.from_parquet(sorted(str(p) for p in (root / "meta/episodes").glob("*/*.parquet")))
    assert len(eps) == info["total_episodes"]
    assert eps[len(eps) - 1]["dataset_to_index"] == info["total_frames"]
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    tasks.index.name = "task"
    for i in range(len(tasks)):
        assert int(tasks.loc[tasks.iloc[i].name].task_index) == i
    print(f"ok: {len(ds)} frames in {len(paths)} file(s), {len(eps)} episodes, {len(info['features'])} features "
          f"equal through datasets {datasets.__version__} and pyarrow {pa.__version__}; tasks (pandas "
          f"{pd.__version__} index): {list(tasks.index)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
