"""Loads a `fiveshot export lerobot` dataset with LeRobot itself and reads every frame.

Not run in CI (it needs torch): see docs/LEROBOT.md for the command and its last result.

usage: HF_HUB_OFFLINE=1 python load_with_lerobot.py DATASET
"""

import os
import sys
import time

os.environ["HF_HUB_OFFLINE"] = "1"  # a complete local dataset never needs the Hub

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

root = sys.argv[1]
for backend in ["pyav", "torchcodec"]:
    start = time.time()
    ds = LeRobotDataset("local/fiveshot", root=root, video_backend=backend)
    # Every frame: each decoded video frame is checked against LeRobot's 1e-4 s tolerance.
    items = [ds[i] for i in range(len(ds))]
    first, last = items[0], items[-1]
    print(
        backend,
        f"{len(ds)} frames, {ds.num_episodes} episodes, {ds.fps} fps, {ds.meta.total_tasks} tasks,",
        f"videos {ds.meta.video_keys}",
    )
    print({k: (str(v.dtype), tuple(v.shape)) if isinstance(v, torch.Tensor) else v for k, v in first.items()})
    print("last frame:", last["episode_index"].item(), last["frame_index"].item(), repr(last["task"]))
    # What a policy's data loader asks for: a frame history and an action chunk.
    dsd = LeRobotDataset(
        "local/fiveshot",
        root=root,
        video_backend=backend,
        delta_timestamps={"observation.images.front": [-1 / ds.fps, 0.0], "action": [0.0, 1 / ds.fps]},
    )
    x = dsd[0]
    print(
        "with delta_timestamps:",
        tuple(x["observation.images.front"].shape),
        "action_is_pad",
        x["action_is_pad"].tolist(),
        f"({time.time() - start:.1f} s)",
    )
