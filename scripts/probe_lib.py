"""What scripts/probe-encoder.py and scripts/probe-conditioning.py share: safetensors files as numpy
arrays (through safetensors_io.py), recorded episodes (stwam-sim --record) and one stwam-act run."""
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402  (next to this file)

DTYPES = {"F32": np.float32, "I64": np.int64}


def write_safetensors(path, arrays):
    codes = {np.dtype(np.float32): "F32", np.dtype(np.int64): "I64"}
    safetensors_io.write(path, {k: (codes[a.dtype], a.shape, np.ascontiguousarray(a).tobytes())
                                for k, a in arrays.items()})


def read_safetensors(path):
    return {k: np.frombuffer(data, DTYPES[dtype]).reshape(shape)
            for k, (dtype, shape, data) in safetensors_io.read(path).items() if dtype in DTYPES}


def load_episodes(data, task, limit=None):
    """The unshifted successful episodes of `task` in `data`, in name order (at most `limit`): dicts of
    instruction, states [T, S], actions [T, A] and frame(t) -> [H, W, 3] uint8 (the cameras side by side,
    in the dataset's order, as the demo models compose them; read from the files when asked for)."""
    layout = json.load(open(os.path.join(data, "dataset.json")))
    cams, sdim, adim = layout["cameras"], layout["state_dim"], layout["action_dim"]
    episodes = []
    for name in sorted(os.listdir(data)):
        if limit is not None and len(episodes) == limit:
            break
        if not name.startswith("episode_"):
            continue
        path = os.path.join(data, name)
        meta = json.load(open(os.path.join(path, "meta.json")))
        if meta["task"] != task or meta.get("shift", "none") != "none" or not meta.get("success", True):
            continue
        cameras = [np.memmap(os.path.join(path, c["name"] + ".rgb"), np.uint8, "r")
                   .reshape(-1, c["height"], c["width"], 3) for c in cams]
        states = np.fromfile(os.path.join(path, "states.f32"), np.float32).reshape(-1, sdim)
        episodes.append({"instruction": meta["instruction"], "states": states,
                         "actions": np.fromfile(os.path.join(path, "actions.f32"), np.float32).reshape(-1, adim),
                         "frame": lambda t, cameras=cameras: np.concatenate([c[t] for c in cameras], 1)})
    if not episodes:
        sys.exit(f"no unshifted successful {task} episodes in {data}")
    return episodes


def model_image(frames):
    """uint8 [N, H, W, 3] -> the model's float32 [N, 3, H, W] in [-1, 1]."""
    return (frames.astype(np.float32) / 127.5 - 1).transpose(0, 3, 1, 2).copy()


def run_act(build_dir, model_dir, image, state, seeds, instruction=None):
    """One batched stwam-act call: the outputs (actions [N, H, A], current_dino [N, D, h, w]). With
    `instruction` the model's text encoder encodes it; without, the text context is zeros."""
    n = len(image)
    tensors = {"image": image, "state": state.astype(np.float32), "noise_seed": np.asarray(seeds, np.int64)}
    flags = []
    if instruction is None:
        config = json.load(open(os.path.join(model_dir, "config.json")))
        tensors["context"] = np.zeros((n, config["text"]["max_length"], config["mot"]["text_dim"]), np.float32)
    else:
        flags = ["--instruction=" + instruction]
    with tempfile.TemporaryDirectory() as tmp:
        inputs, out = os.path.join(tmp, "in.safetensors"), os.path.join(tmp, "out.safetensors")
        write_safetensors(inputs, tensors)
        subprocess.run([os.path.join(build_dir, "model", "stwam-act"), "--model_dir=" + model_dir,
                        "--inputs=" + inputs, "--out=" + out] + flags, check=True, stdout=subprocess.DEVNULL)
        return {k: v.astype(np.float32) for k, v in read_safetensors(out).items()}
