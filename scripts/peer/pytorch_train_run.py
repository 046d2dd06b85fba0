#!/usr/bin/env python3
"""The PyTorch peer of a real HyperPose training run, for counting the steps both complete in
the same wall-clock budget on the same machine, one after the other (a shared machine's speed
drifts by 2-3x from day to day, so step counts are only comparable when measured together).

What `hyperpose bench quality --heads hyper --minutes M` trains, in PyTorch: the SYMSOL-lite
renders in the TFDS `symmetric_solids` layout (the `--data-dir` that `bench quality` writes),
decoded from PNG by a DataLoader worker process and shuffled; torchvision ResNet-18 from
scratch with ImageNet normalisation; the hypernetwork head of `pytorch_train_step.py` (the
paper's positional encoding with 4 frequencies, 72 -> 256 -> 1); batch 16; 4096 uniform random
queries per image whose last one is the ground truth; Adam at 1e-4 with linear warm-up over 5 %
of the planned iterations, then cosine decay; training stops at the budget. Nothing else is
timed: no evaluation, no checkpoints (HyperPose's run writes ten, about 1 % of its time).

The TFRecord shards are read with a small reader here (framing and the tf.train.Example
protobuf), so no TensorFlow is needed.

Usage (needs torch, torchvision and Pillow):
    python3 scripts/peer/pytorch_train_run.py --data data/symsol1-lite-64px-train4000s0-test50s1 \\
        --minutes 10 [--planned 3000] [--threads 2] [--workers 1]
Prints one JSON line per 100 steps and a final one:
    {"run": "pytorch", "steps": ..., "seconds": ..., "seconds_per_step": ..., "final_loss": ...}
"""
import argparse
import glob
import io
import json
import math
import os
import struct
import time

import numpy as np
import torch
import torchvision
from PIL import Image

from pytorch_train_step import Hyper, positional, random_rotations


def varint(buf, i):
    out, shift = 0, 0
    while True:
        b = buf[i]
        i += 1
        out |= (b & 0x7F) << shift
        if b < 0x80:
            return out, i
        shift += 7


def fields(buf):
    """(field number, wire type, value) of a protobuf message; length-delimited values as bytes."""
    i, n = 0, len(buf)
    while i < n:
        key, i = varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = varint(buf, i)
        elif wt == 1:
            v, i = buf[i : i + 8], i + 8
        elif wt == 2:
            ln, i = varint(buf, i)
            v, i = buf[i : i + ln], i + ln
        elif wt == 5:
            v, i = buf[i : i + 4], i + 4
        else:
            raise ValueError(f"protobuf wire type {wt} is not used by tf.train.Example")
        yield num, wt, v


def parse_example(buf):
    """tf.train.Example -> {name: bytes list | float array | int list}."""
    out = {}
    for num, _, features in fields(buf):
        if num != 1:
            continue
        for num, _, entry in fields(features):
            if num != 1:
                continue
            key, value = None, None
            for num, _, v in fields(entry):
                if num == 1:
                    key = v.decode()
                elif num == 2:
                    value = v
            for kind, _, lst in fields(value):
                vals = [v for n, _, v in fields(lst) if n == 1]
                if kind == 1:
                    out[key] = vals
                elif kind == 2:
                    out[key] = np.frombuffer(b"".join(vals), dtype="<f4") if vals else np.zeros(0, "<f4")
                elif kind == 3:
                    ints = []
                    for v in vals:
                        j = 0
                        while isinstance(v, bytes) and j < len(v):
                            x, j = varint(v, j)
                            ints.append(x)
                        if isinstance(v, int):
                            ints.append(v)
                    out[key] = ints
    return out


def records(path):
    with open(path, "rb") as f:
        data = f.read()
    i = 0
    while i < len(data):
        (n,) = struct.unpack_from("<Q", data, i)
        i += 12  # length and its CRC
        yield data[i : i + n]
        i += n + 4  # payload CRC


class Symsol(torch.utils.data.Dataset):
    def __init__(self, root, split):
        pattern = os.path.join(root, "symmetric_solids", "1.0.0", f"symmetric_solids-{split}.tfrecord-*")
        shards = sorted(glob.glob(pattern))
        if not shards:
            raise SystemExit(f"no TFRecord shards match {pattern}")
        self.items = []
        for s in shards:
            for r in records(s):
                ex = parse_example(r)
                self.items.append((ex["image"][0], ex["rotation"].reshape(3, 3).copy()))

    def __len__(self):
        return len(self.items)

    def __getitem__(self, k):
        png, rot = self.items[k]
        img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32) / 255.0
        return torch.from_numpy(img).permute(2, 0, 1), torch.from_numpy(rot)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--planned", type=int, default=3000, help="iterations the schedule is planned for")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--lr", type=float, default=1e-4)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    t_load = time.perf_counter()
    ds = Symsol(a.data, "train")
    loader = torch.utils.data.DataLoader(
        ds, batch_size=a.batch, shuffle=True, num_workers=a.workers, drop_last=True, persistent_workers=a.workers > 0
    )
    trunk = torchvision.models.resnet18(num_classes=1000)
    trunk.fc = torch.nn.Identity()
    head = Hyper()
    mean = torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1)
    opt = torch.optim.Adam(list(trunk.parameters()) + list(head.parameters()), lr=a.lr)
    warm = max(1, round(0.05 * a.planned))

    def lr_at(s):
        if s < warm:
            return a.lr * (s + 1) / warm
        return a.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - warm) / max(1, a.planned - warm))))

    gen = torch.Generator().manual_seed(1)
    print(json.dumps({"run": "pytorch", "event": "start", "train_images": len(ds),
                      "index_seconds": time.perf_counter() - t_load, "torch": torch.__version__}), flush=True)
    budget = a.minutes * 60.0
    start = time.perf_counter()
    steps, loss = 0, float("nan")
    done = False
    while not done:
        for images, gt in loader:
            if time.perf_counter() - start >= budget or steps >= a.planned:
                done = True
                break
            for g in opt.param_groups:
                g["lr"] = lr_at(steps)
            b = images.shape[0]
            rots = random_rotations(b * a.queries, gen).reshape(b, a.queries, 3, 3)
            fix = rots[:, -1].transpose(1, 2) @ gt
            rots = rots @ fix.unsqueeze(1)
            x = positional(rots.reshape(b, a.queries, 9))
            logits = head(trunk((images - mean) / std), x)
            lv = -torch.log_softmax(logits, dim=1)[:, -1].mean()
            opt.zero_grad(set_to_none=True)
            lv.backward()
            opt.step()
            steps += 1
            loss = lv.item()
            if steps % 100 == 0:
                el = time.perf_counter() - start
                print(json.dumps({"run": "pytorch", "steps": steps, "seconds": el, "loss": loss}), flush=True)
    el = time.perf_counter() - start
    print(json.dumps({"run": "pytorch", "event": "done", "steps": steps, "seconds": el,
                      "seconds_per_step": el / max(1, steps), "final_loss": loss, "planned": a.planned,
                      "minutes": a.minutes, "threads": a.threads, "workers": a.workers}), flush=True)


if __name__ == "__main__":
    main()
