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
        [--device cpu|cuda] [--backbone resnet18|resnet34|resnet50|resnet101] [--width 64]
`--backbone resnet50 --size 224` is configs/symsol1-paper.toml's step; `--width 32 --queries 1024`
the lite config's (`hyperpose bench train-step --backbone-width 32`). On a GPU the timing waits
for the device (torch.cuda.synchronize) before reading the clock.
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
    freqs = math.pi * (2.0 ** (torch.arange(m, dtype=r.dtype, device=r.device) / m))
    x = r.unsqueeze(-1) * freqs  # [..., 9, m]
    x = x.flatten(-2)
    return torch.cat([torch.cos(x), torch.sin(x)], dim=-1)  # [..., 72]


def random_rotations(n, gen, device="cpu"):
    q = torch.randn(n, 4, generator=gen).to(device)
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


def narrow_resnet(block, layers, width):
    """torchvision's ResNet with `width` channels in the first stage instead of 64 (and 2x, 4x,
    8x after), as HyperPose's backbone_width."""

    class Narrow(torchvision.models.resnet.ResNet):
        def __init__(self):
            torch.nn.Module.__init__(self)
            self._norm_layer = torch.nn.BatchNorm2d
            self.inplanes, self.dilation, self.groups, self.base_width = width, 1, 1, 64
            self.conv1 = torch.nn.Conv2d(3, width, 7, 2, 3, bias=False)
            self.bn1 = torch.nn.BatchNorm2d(width)
            self.relu = torch.nn.ReLU(inplace=True)
            self.maxpool = torch.nn.MaxPool2d(3, 2, 1)
            self.layer1 = self._make_layer(block, width, layers[0])
            self.layer2 = self._make_layer(block, 2 * width, layers[1], stride=2)
            self.layer3 = self._make_layer(block, 4 * width, layers[2], stride=2)
            self.layer4 = self._make_layer(block, 8 * width, layers[3], stride=2)
            self.avgpool = torch.nn.AdaptiveAvgPool2d((1, 1))
            self.fc = torch.nn.Linear(8 * width * block.expansion, 1000)

    return Narrow()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--head", choices=["hyper", "ipdf"], default="hyper")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--backbone", choices=["resnet18", "resnet34", "resnet50", "resnet101"], default="resnet18")
    ap.add_argument("--width", type=int, default=64, help="channels of the first stage (torchvision: 64)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    dev = torch.device(a.device)
    if a.width == 64:
        trunk = getattr(torchvision.models, a.backbone)(num_classes=1000)
    else:
        # HyperPose's backbone_width scales every stage's channels: a narrower torchvision ResNet.
        basic = a.backbone in ("resnet18", "resnet34")
        block = torchvision.models.resnet.BasicBlock if basic else torchvision.models.resnet.Bottleneck
        layers = {"resnet18": [2, 2, 2, 2], "resnet34": [3, 4, 6, 3], "resnet50": [3, 4, 6, 3],
                  "resnet101": [3, 4, 23, 3]}[a.backbone]
        trunk = narrow_resnet(block, layers, a.width)
    feat = trunk.fc.in_features
    trunk.fc = torch.nn.Identity()
    head = Hyper(feat=feat) if a.head == "hyper" else Ipdf(feat=feat)
    trunk, head = trunk.to(dev), head.to(dev)
    params = list(trunk.parameters()) + list(head.parameters())
    opt = torch.optim.Adam(params, lr=1e-4)
    gen = torch.Generator().manual_seed(1)
    images = torch.rand(a.batch, 3, a.size, a.size, generator=gen).to(dev)
    gt = random_rotations(a.batch, gen, dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    def step():
        sync()
        t = time.perf_counter()
        rots = random_rotations(a.batch * a.queries, gen, dev).reshape(a.batch, a.queries, 3, 3)
        # Right-multiply by Q_last^T R_gt so that the last query is the ground truth.
        fix = rots[:, -1].transpose(1, 2) @ gt
        rots = rots @ fix.unsqueeze(1)
        x = positional(rots.reshape(a.batch, a.queries, 9))
        logits = head(trunk(images), x)
        loss = -torch.log_softmax(logits, dim=1)[:, -1].mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()
        return time.perf_counter() - t, float(loss)

    step()
    runs = [step()[0] for _ in range(a.runs)]
    print(json.dumps({
        "bench": "train-step", "impl": "pytorch", "torch": torch.__version__, "threads": a.threads,
        "device": a.device, "backbone": a.backbone, "width": a.width,
        "head": a.head, "batch": a.batch, "size": a.size, "queries": a.queries,
        "median_s": statistics.median(runs), "runs_s": runs,
    }))


if __name__ == "__main__":
    main()
