"""Checks a fiveshot LeRobot export with the libraries LeRobot itself reads it with.

pyarrow (the tables, as `datasets` and pandas see them) and PyAV (the videos, LeRobot's pyav
backend): the invariants LeRobot v3.0 relies on (docs/LEROBOT.md), and the values against the
fiveshot dataset reader's own samples in EXPECTED (a JSON the Rust test writes).

usage: check_lerobot.py DATASET EXPECTED
"""

import json
import math
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

root = Path(sys.argv[1])
expected = json.loads(Path(sys.argv[2]).read_text())
fps = expected["fps"]
failures = []


def check(cond, what):
    if not cond:
        failures.append(what)


# meta/info.json
info = json.loads((root / "meta/info.json").read_text())
check(info["codebase_version"] == "v3.0", f"codebase_version {info['codebase_version']}")
check(isinstance(info["fps"], int) and info["fps"] == fps, f"fps {info['fps']!r}")
check(info["total_frames"] == len(expected["frames"]), f"total_frames {info['total_frames']}")
check(info["total_episodes"] == len(expected["episodes"]), f"total_episodes {info['total_episodes']}")
check(info["total_tasks"] == len(expected["tasks"]), f"total_tasks {info['total_tasks']}")
check("total_videos" not in info and "total_chunks" not in info, "v2.1 keys in info.json")
features = info["features"]
video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
check(sorted(video_keys) == ["observation.images.front", "observation.images.wrist"], f"videos {video_keys}")
for k in ["timestamp", "frame_index", "episode_index", "index", "task_index"]:
    check(features[k]["shape"] == [1], f"{k} shape {features[k]['shape']}")
check(features["observation.state"]["names"] == expected["state_names"], "state names")
check(features["action"]["names"] == ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"], "action names")

# data/: every parquet two levels down, in order; exactly the declared non-video features.
files = sorted((root / "data").glob("*/*.parquet"))
check(len(files) == 1, f"data files {files}")
table = pa.concat_tables([pq.read_table(f) for f in files])
declared = {k for k, f in features.items() if f["dtype"] != "video"}
check(set(table.column_names) == declared, f"data columns {table.column_names} vs {declared}")
for k in ["observation.state", "action"]:
    t = table.schema.field(k).type
    n = features[k]["shape"][0]
    check(pa.types.is_fixed_size_list(t) and t.list_size == n and t.value_type == pa.float32(), f"{k} type {t}")
check(table.schema.field("timestamp").type == pa.float32(), "timestamp type")
for k in ["frame_index", "episode_index", "index", "task_index"]:
    check(table.schema.field(k).type == pa.int64(), f"{k} type")
n = table.num_rows
index = table["index"].to_numpy()
check(np.array_equal(index, np.arange(n)), "index is not 0..n in row order")
frame_index = table["frame_index"].to_numpy()
ts = table["timestamp"].to_numpy()
check(np.allclose(ts, (frame_index / fps).astype(np.float32), atol=1e-6), "timestamp != frame_index / fps")
state = np.stack(table["observation.state"].to_numpy(zero_copy_only=False))
action = np.stack(table["action"].to_numpy(zero_copy_only=False))
want_state = np.array([f["state"] for f in expected["frames"]], dtype=np.float32)
want_action = np.array([f["action"] for f in expected["frames"]], dtype=np.float32)
check(state.shape == want_state.shape, f"state shape {state.shape}")
check(np.abs(state - want_state).max() < 1e-6, f"state differs by {np.abs(state - want_state).max()}")
check(np.abs(action - want_action).max() < 1e-6, f"action differs by {np.abs(action - want_action).max()}")
check(
    table["episode_index"].to_pylist() == [f["episode_index"] for f in expected["frames"]],
    "episode_index",
)

# meta/tasks.parquet: the task string is the pandas index (LeRobot reads tasks.iloc[i].name).
tasks = pq.read_table(root / "meta/tasks.parquet")
check(tasks.schema.pandas_metadata["index_columns"] == ["task"], f"tasks pandas metadata {tasks.schema.pandas_metadata}")
check(tasks["task"].to_pylist() == expected["tasks"], f"tasks {tasks['task'].to_pylist()}")
check(tasks["task_index"].to_pylist() == list(range(len(expected["tasks"]))), "task_index")
task_of_frame = [expected["tasks"][i] for i in table["task_index"].to_pylist()]
check(task_of_frame == [expected["episodes"][f["episode_index"]]["task"] for f in expected["frames"]], "frame tasks")

# meta/episodes/: row i is episode i; its frames and its span of each video.
eps = pa.concat_tables([pq.read_table(f) for f in sorted((root / "meta/episodes").glob("*/*.parquet"))])
check(eps["episode_index"].to_pylist() == list(range(len(expected["episodes"]))), "episode rows")
start = 0
for i, e in enumerate(expected["episodes"]):
    row = {k: eps[k][i].as_py() for k in eps.column_names}
    check(row["length"] == e["length"], f"episode {i} length {row['length']}")
    check(row["tasks"] == [e["task"]], f"episode {i} tasks {row['tasks']}")
    check((row["dataset_from_index"], row["dataset_to_index"]) == (start, start + e["length"]), f"episode {i} range")
    for key in video_keys:
        frm = row[f"videos/{key}/from_timestamp"]
        to = row[f"videos/{key}/to_timestamp"]
        check(abs(frm - start / fps) < 1e-9 and abs(to - (start + e["length"]) / fps) < 1e-9, f"episode {i} {key} span {frm}-{to}")
        check(row[f"stats/{key}/mean"] is not None and len(row[f"stats/{key}/mean"]) == 3, f"episode {i} {key} stats")
    start += e["length"]

# meta/stats.json: every feature, LeRobot's ten statistics.
stats = json.loads((root / "meta/stats.json").read_text())
for k in features:
    for s in ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]:
        check(s in stats.get(k, {}), f"stats {k}/{s}")
check(np.allclose(stats["observation.state"]["mean"], want_state.mean(0), atol=1e-5), "state mean")
check(np.array(stats["observation.images.front"]["mean"]).shape == (3, 1, 1), "image stats shape")

# videos/: constant rate, frame j at j / fps (LeRobot's tolerance 1e-4 s), one frame per row,
# and the pixels of the frames the reader gave.
def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


worst = math.inf
for key in video_keys:
    camera = key.rsplit(".", 1)[1]
    path = root / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        check(stream.codec_context.name in ("h264", "libdav1d", "av1", "libaom-av1"), f"{key} codec {stream.codec_context.name}")
        check(abs(float(stream.average_rate) - fps) < 1e-9, f"{key} rate {stream.average_rate}")
        frames = [f for f in container.decode(stream)]
    check(len(frames) == n, f"{key}: {len(frames)} frames, {n} rows")
    for j, f in enumerate(frames):
        if abs(f.time - j / fps) > 1e-4:
            check(False, f"{key}: frame {j} at {f.time} s, not {j / fps}")
            break
    for probe in expected["probes"]:
        if probe["camera"] != camera:
            continue
        want = np.frombuffer(Path(probe["rgb"]).read_bytes(), dtype=np.uint8).reshape(probe["height"], probe["width"], 3)
        got = frames[probe["index"]].to_ndarray(format="rgb24")
        check(got.shape == want.shape, f"{key} frame {probe['index']} shape {got.shape}")
        if got.shape == want.shape:
            worst = min(worst, psnr(got, want))

check(worst >= expected["min_psnr_db"], f"PSNR {worst:.1f} dB < {expected['min_psnr_db']} dB")
if failures:
    print("\n".join(failures))
    sys.exit(1)
print(json.dumps({"frames": n, "episodes": len(expected["episodes"]), "min_psnr_db": round(worst, 1)}))
