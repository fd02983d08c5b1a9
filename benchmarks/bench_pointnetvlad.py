"""PointNetVLAD speed: our matmul layout against the public Conv2d layout, side by side in one process.

Run:  python benchmarks/bench_pointnetvlad.py [--batches 8 32] [--steps 3] [--quick]

What it does:
1. builds ``ReferencePointNetVLAD`` below, a layer-for-layer copy of the public PyTorch port's layout
   (``Conv2d`` with 1x3 / 1x1 kernels on unsqueezed 4-D tensors, ``MaxPool2d`` over the points),
   loads our model's weights into it and checks that both give the same outputs and gradients;
2. measures the machine's fp32 and bf16 matmul GFLOP/s (2 threads, same process);
3. for each layout, precision (fp32, bf16 autocast) and batch size: training clouds/s
   (forward + backward + Adam step, train mode), inference clouds/s (eval, no_grad) and the peak
   resident memory increase of the step (RSS high-water mark via a sampling thread);
4. prints one JSON line per measurement. ``ceiling_fraction`` is the training speed divided by the
   fp32 matmul ceiling (measured GFLOP/s / FLOP per training cloud, REFERENCE.md section 5: ~7 GFLOP).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import threading
import time

import torch
import torch.nn.functional as F
from torch import nn

from lifelongpr.models.pointnetvlad import PointNetVLAD, load_public_state_dict

# torch 2.13 CPU bug met by the public layout: BatchNorm2d's backward is wrong when grad_output is a
# (B, C, N, 1) tensor with strides (N*C, 1, C, N*C), which is exactly the gradient that the public
# NetVLAD's ``x.transpose(1, 3).contiguous()`` hands back to ``bn5``. Repro:
#     bn = nn.BatchNorm2d(8); x = torch.randn(2, 8, 5, 1, requires_grad=True)
#     g = torch.randn(2, 1, 5, 8).transpose(1, 3); bn(x).backward(g)
#     (bn.bias.grad - g.sum((0, 2, 3))).abs().max()   # ~9, not 0; g.contiguous() gives 2e-7
# So the literal public layout trains with wrong gradients for everything below NetVLAD. The
# speed runs time the literal layout; the gradient check uses ``fix_bn_grad=True`` (a contiguous
# gradient) and a finite difference.

# FLOP per training cloud (forward + backward) of PointNetVLAD at 4096 points, REFERENCE.md section 5.
TRAIN_FLOP_PER_CLOUD = 7e9


# ----------------------------------------------------------------------------------------------
# Reference layout: the public port's way of writing the network (Conv2d, 4-D tensors).
# ----------------------------------------------------------------------------------------------
class RefSTN(nn.Module):
    def __init__(self, num_points: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.conv1 = nn.Conv2d(1 if k == 3 else k, 64, (1, 3 if k == 3 else 1))
        self.conv2 = nn.Conv2d(64, 128, (1, 1))
        self.conv3 = nn.Conv2d(128, 1024, (1, 1))
        self.mp1 = nn.MaxPool2d((num_points, 1), 1)
        self.fc1 = nn.Linear(1024, 512)
        self.fc2 = nn.Linear(512, 256)
        self.fc3 = nn.Linear(256, k * k)

    def forward(self, x):  # x: (B, 1, N, 3) or (B, 64, N, 1)
        b = x.shape[0]
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        x = self.mp1(x).view(-1, 1024)
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        x = self.fc3(x)
        iden = torch.eye(self.k, dtype=x.dtype).view(1, self.k * self.k).repeat(b, 1)
        return (x + iden).view(-1, self.k, self.k)


class RefPointNetFeat(nn.Module):
    def __init__(self, num_points: int) -> None:
        super().__init__()
        self.stn = RefSTN(num_points, 3)
        self.feature_trans = RefSTN(num_points, 64)
        self.conv1 = nn.Conv2d(1, 64, (1, 3))
        self.conv2 = nn.Conv2d(64, 64, (1, 1))
        self.conv3 = nn.Conv2d(64, 64, (1, 1))
        self.conv4 = nn.Conv2d(64, 128, (1, 1))
        self.conv5 = nn.Conv2d(128, 1024, (1, 1))
        self.bn1 = nn.BatchNorm2d(64)
        self.bn2 = nn.BatchNorm2d(64)
        self.bn3 = nn.BatchNorm2d(64)
        self.bn4 = nn.BatchNorm2d(128)
        self.bn5 = nn.BatchNorm2d(1024)

    def forward(self, x, feat=None):  # x: (B, 1, N, 3)
        b = x.shape[0]
        trans = self.stn(x)
        x = torch.matmul(x.squeeze(1), trans).view(b, 1, -1, 3)
        if feat is not None:
            x = x + feat
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        f_trans = self.feature_trans(x)
        x = x.squeeze(-1)
        x = torch.matmul(x.transpose(1, 2), f_trans).transpose(1, 2).contiguous().view(b, 64, -1, 1)
        x = F.relu(self.bn3(self.conv3(x)))
        x = F.relu(self.bn4(self.conv4(x)))
        return self.bn5(self.conv5(x))  # (B, 1024, N, 1)


class _ContiguousGrad(torch.autograd.Function):
    """Identity whose backward makes the gradient contiguous (works around the BN2d bug below)."""

    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return g.contiguous()


class RefNetVLAD(nn.Module):
    def __init__(self, feature_size: int, max_samples: int, cluster_size: int, output_dim: int):
        super().__init__()
        self.fix_bn_grad = False
        self.feature_size, self.max_samples, self.cluster_size = feature_size, max_samples, cluster_size
        s = 1 / math.sqrt(feature_size)
        self.cluster_weights = nn.Parameter(torch.randn(feature_size, cluster_size) * s)
        self.cluster_weights2 = nn.Parameter(torch.randn(1, feature_size, cluster_size) * s)
        self.hidden1_weights = nn.Parameter(torch.randn(cluster_size * feature_size, output_dim) * s)
        self.bn1 = nn.BatchNorm1d(cluster_size)
        self.bn2 = nn.BatchNorm1d(output_dim)
        self.context_gating = RefGating(output_dim)

    def forward(self, x):  # (B, C, N, 1)
        if self.fix_bn_grad:
            x = _ContiguousGrad.apply(x)
        x = x.transpose(1, 3).contiguous().view(-1, self.max_samples, self.feature_size)
        act = torch.matmul(x, self.cluster_weights).view(-1, self.cluster_size)
        act = self.bn1(act).view(-1, self.max_samples, self.cluster_size)
        act = torch.softmax(act, dim=-1)
        a = act.sum(-2, keepdim=True) * self.cluster_weights2
        vlad = torch.matmul(act.transpose(2, 1), x).transpose(2, 1) - a
        vlad = F.normalize(vlad, dim=1, p=2).reshape(-1, self.cluster_size * self.feature_size)
        vlad = F.normalize(vlad, dim=1, p=2)
        return self.context_gating(self.bn2(torch.matmul(vlad, self.hidden1_weights)))


class RefGating(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gating_weights = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.bn1 = nn.BatchNorm1d(dim)

    def forward(self, x):
        return x * torch.sigmoid(self.bn1(torch.matmul(x, self.gating_weights)))


class ReferencePointNetVLAD(nn.Module):
    def __init__(self, num_points: int = 4096) -> None:
        super().__init__()
        self.point_net = RefPointNetFeat(num_points)
        self.net_vlad = RefNetVLAD(1024, num_points, 64, 256)

    def forward(self, clouds, prompt=None):  # clouds (B, N, 3)
        feat = None if prompt is None else prompt.unsqueeze(1)
        return self.net_vlad(self.point_net(clouds.unsqueeze(1), feat))


# ----------------------------------------------------------------------------------------------
# Measurement helpers
# ----------------------------------------------------------------------------------------------
def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakRSS:
    """Samples the resident set size every 2 ms; ``peak - base`` is the step's memory high-water mark."""

    def __enter__(self):
        gc.collect()
        self.base = _rss_bytes()
        self.peak = self.base
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(0.002)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss_bytes())

    @property
    def mib(self) -> float:
        return (self.peak - self.base) / 2**20


def matmul_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    a = torch.randn(n, n).to(dtype)
    b = torch.randn(n, n).to(dtype)
    a @ b
    best = 0.0
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        best = max(best, 2 * n**3 / (time.perf_counter() - t) / 1e9)
    return best


def _autocast(precision: str):
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=(precision == "bf16"))


def train_speed(model, clouds, precision, steps):
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)

    def step():
        opt.zero_grad(set_to_none=True)
        with _autocast(precision):
            out = model(clouds)
        out.float().square().mean().backward()
        opt.step()

    step()  # warm-up (allocations, Adam state)
    with PeakRSS() as mem:
        t = time.perf_counter()
        for _ in range(steps):
            step()
        dt = (time.perf_counter() - t) / steps
    return clouds.shape[0] / dt, mem.mib


@torch.no_grad()
def infer_speed(model, clouds, precision, steps):
    model.eval()
    with _autocast(precision):
        model(clouds)
        with PeakRSS() as mem:
            t = time.perf_counter()
            for _ in range(steps):
                model(clouds)
            dt = (time.perf_counter() - t) / steps
    return clouds.shape[0] / dt, mem.mib


def finite_difference_check(ours, ref, clouds) -> dict:
    """d loss / d bn5.bias[0] by a float64 central difference against both layouts' autograd."""
    ours, ref = ours.double(), ref.double()
    x = clouds.double()
    ours.train(), ref.train()
    ref.net_vlad.fix_bn_grad = False
    for model in (ours, ref):
        model.zero_grad()
        model(x).square().mean().backward()
    p = ours.point_net.bn5.bias
    eps = 1e-6
    with torch.no_grad():
        p[0] += eps
        up = ours(x).square().mean().item()
        p[0] -= 2 * eps
        down = ours(x).square().mean().item()
        p[0] += eps
    fd = (up - down) / (2 * eps)
    res = {"fd_bn5_bias0": fd, "ours_grad": p.grad[0].item(),
           "reference_literal_grad": ref.point_net.bn5.bias.grad[0].item()}
    ours.float(), ref.float()
    return res


def check_same(ours, ref, clouds) -> dict:
    """Same outputs (train and eval mode) and gradients in fp32; returns the max abs differences."""
    ref.net_vlad.fix_bn_grad = True
    ours.train(), ref.train()
    ours.zero_grad(), ref.zero_grad()
    a, b = ours(clouds), ref(clouds)
    a.square().mean().backward()
    b.square().mean().backward()
    grad_rel = 0.0
    ref_params = dict(ref.named_parameters())
    for name, p in ours.named_parameters():
        q = ref_params[name]
        if p.grad is None or q.grad is None or "bias" in name:  # conv biases before BN: true grad 0
            continue
        scale = q.grad.abs().max().item()
        if scale > 0:
            grad_rel = max(grad_rel, (p.grad - q.grad.reshape(p.grad.shape)).abs().max().item() / scale)
    ref.net_vlad.fix_bn_grad = False
    ours.eval(), ref.eval()
    with torch.no_grad():
        ev = (ours(clouds) - ref(clouds)).abs().max().item()
    return {"train_out_maxabs": (a - b).abs().max().item(), "eval_out_maxabs": ev,
            "grad_max_rel": grad_rel, "out_scale": b.abs().max().item()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    ap.add_argument("--quick", action="store_true", help="B=8 only, 2 steps")
    args = ap.parse_args(argv)
    if args.quick:
        args.batches, args.steps, args.rounds = [8], 2, 1
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    ours = PointNetVLAD()
    with torch.no_grad():  # non-trivial transforms so the STNs matter in the check
        for stn in (ours.point_net.stn, ours.point_net.feature_trans):
            stn.fc3.weight.normal_(0.0, 1e-3)
    ref = ReferencePointNetVLAD(args.points)
    ref.load_state_dict({k: v.reshape(ref.state_dict()[k].shape) for k, v in ours.state_dict().items()})
    check = check_same(ours, ref, torch.rand(4, args.points, 3) * 2 - 1)
    check.update(bench="pointnetvlad", kind="equivalence", ok=check["eval_out_maxabs"] < 1e-3
                 and check["train_out_maxabs"] < 1e-3 and check["grad_max_rel"] < 1e-3)
    print(json.dumps(check), flush=True)
    state = {k: v.clone() for k, v in ours.state_dict().items()}
    small_ref = ReferencePointNetVLAD(256)
    small_ref.load_state_dict(ref.state_dict())
    fd = finite_difference_check(ours, small_ref, torch.rand(3, 256, 3) * 2 - 1)
    fd.update(bench="pointnetvlad", kind="finite_difference")
    print(json.dumps(fd), flush=True)
    ours.load_state_dict(state)
    # round trip through the public-layout loader as well
    load_public_state_dict(ours, ref.state_dict())

    gf = {"fp32": matmul_gflops(torch.float32), "bf16": matmul_gflops(torch.bfloat16)}
    print(json.dumps({"bench": "pointnetvlad", "kind": "matmul", "threads": args.threads,
                      "fp32_gflops": round(gf["fp32"], 1), "bf16_gflops": round(gf["bf16"], 1)}),
          flush=True)
    ceiling = gf["fp32"] * 1e9 / TRAIN_FLOP_PER_CLOUD

    for bsz in args.batches:
        clouds = torch.rand(bsz, args.points, 3) * 2 - 1
        for precision in args.precisions:
            best: dict = {}
            # Alternate the layouts for several rounds and keep each one's best: the machine is
            # shared, so a single pass can be skewed by other load.
            for _ in range(args.rounds):
                for layout, model in (("reference_conv2d", ref), ("ours_matmul", ours)):
                    tr, tr_mem = train_speed(model, clouds, precision, args.steps)
                    inf, inf_mem = infer_speed(model, clouds, precision, args.steps)
                    old = best.get(layout, (0.0, 0.0, 0.0, 0.0))
                    best[layout] = (max(old[0], tr), max(old[1], inf), max(old[2], tr_mem),
                                    max(old[3], inf_mem))
                    gc.collect()
            for layout in ("reference_conv2d", "ours_matmul"):
                tr, inf, tr_mem, inf_mem = best[layout]
                rec = {"bench": "pointnetvlad", "layout": layout, "precision": precision,
                       "batch": bsz, "points": args.points, "threads": args.threads,
                       "rounds": args.rounds, "steps": args.steps,
                       "train_clouds_per_s": round(tr, 2), "infer_clouds_per_s": round(inf, 2),
                       "train_peak_mib": round(tr_mem), "infer_peak_mib": round(inf_mem),
                       "ceiling_fraction_fp32": round(tr / ceiling, 3),
                       "fp32_ceiling_clouds_per_s": round(ceiling, 1)}
                if layout == "ours_matmul":
                    ref_tr, ref_inf = best["reference_conv2d"][:2]
                    rec["train_speedup_vs_reference"] = round(tr / ref_tr, 2)
                    rec["infer_speedup_vs_reference"] = round(inf / ref_inf, 2)
                print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
