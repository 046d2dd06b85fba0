#!/usr/bin/env python3
"""The PyTorch peer of `hyperpose bench train-step`, for timing both on the same machine at
the same time (timings on a shared machine drift by 2-3x from day to day, so a figure is only
comparable with one measured beside it).

The same step as HyperPose's default CPU configuration: torchvision ResNet-18 (from scratch)
on 64x64 images, batch 16; a hypernetwork head (one linear layer from the 512 features to
every parameter of a 72 -> 256 -> 1 MLP, the paper's positional encoding with 4 frequencies);
4096 uniform random query rotations per image whose last one is the ground truth; loss
-log softmax(logits)[last]; Adam. Synthetic random images, as the HyperPose benchmark.

Usage (needs torch and torchvision, e.g. `pip install torch torchvision`):
    python3 scripts/peer/pytorch_train_step.py [--runs 10] [--threads 2] [--head hyper|ipdf]
Prints one JSON line: {"bench": "train-step", "impl": "pytorch", "median_s": ..., "runs_s": [...]}.
"""
import argparse
import json
import math
import statistics
import time

import torch
import torchvision


def positional(r, m=4):
    # r: [..., 9] row-major matrices; the paper's log-linear form [cos(pi 2^{j/m} r), sin(...)].
    freqs = math.pi * (2.0 ** (torch.arange(m, dtype=r.dtype) / m))
    x = r.unsqueeze(-1) * freqs  # [..., 9, m]
    x = x.flatten(-2)
    return torch.cat([torch.cos(x), torch.sin(x)], dim=-1)  # [..., 72]


def random_rotations(n, gen):
    q = torch.randn(n, 4, generator=gen)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=1,
    ).reshape(n, 3, 3)


class Hyper(torch.nn.Module):
    def __init__(self, feat=512, emb=72, hidden=256):
        super().__init__()
        self.emb, self.hidden = emb, hidden
        self.gen = torch.nn.Linear(feat, emb * hidden + 2 * hidden + 1)

    def forward(self, f, x):  # f [B, F], x [B, Q, E]
        p = self.gen(f)
        e, h = self.emb, self.hidden
        w1 = p[:, : e * h].reshape(-1, e, h)
        b1 = p[:, e * h : e * h + h]
        w2 = p[:, e * h + h : e * h + 2 * h]
        b2 = p[:, -1:]
        z = torch.relu(torch.bmm(x, w1) + b1.unsqueeze(1))
        return torch.bmm(z, w2.unsqueeze(2)).squeeze(2) + b2


class Ipdf(torch.nn.Module):
    def __init__(self, feat=512, emb=72, width=256, layers=4):
        super().__init__()
        self.feat = torch.nn.Linear(feat, width)
        self.rot = torch.nn.Linear(emb, width)
        self.layers = torch.nn.ModuleList([torch.nn.Linear(width, width) for _ in range(layers - 1)])
        self.out = torch.nn.Linear(width, 1)

    def forward(self, f, x):
        z = torch.relu(self.rot(x) + self.feat(f).unsqueeze(1))
        for l in self.layers:
            z = torch.relu(l(z))
        return self.out(z).squeeze(2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--head", choices=["hyper", "ipdf"], default="hyper")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    trunk = torchvision.models.resnet18(num_classes=1000)
    trunk.fc = torch.nn.Identity()
    head = Hyper() if a.head == "hyper" else Ipdf()
    params = list(trunk.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, lr=1e-4)
    gen = torch.Generator().manual_seed(1)
    images = torch.rand(a.batch, 3, a.size, a.size, generator=gen)
    gt = random_rotations(a.batch, gen)

    def step():
        t = time.perf_counter()
        rots = random_rotations(a.batch * a.queries, gen).reshape(a.batch, a.queries, 3, 3)
        # Right-multiply by Q_last^T R_gt so that the last query is the ground truth.
        fix = rots[:, -1].transpose(1, 2) @ gt
        rots = rots @ fix.unsqueeze(1)
        x = positional(rots.reshape(a.batch, a.queries, 9))
        logits = head(trunk(images), x)
        loss = -torch.log_softmax(logits, dim=1)[:, -1].mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - t, float(loss)

    step()
    runs = [step()[0] for _ in range(a.runs)]
    print(json.dumps({
        "bench": "train-step", "impl": "pytorch", "torch": torch.__version__, "threads": a.threads,
        "head": a.head, "batch": a.batch, "size": a.size, "queries": a.queries,
        "median_s": statistics.median(runs), "runs_s": runs,
    }))


if __name__ == "__main__":
    main()
