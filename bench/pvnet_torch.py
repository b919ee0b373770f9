#!/usr/bin/env python3
"""PyTorch reference for `dpvl bench train`: the same PVNet network (ResNet18 at output
stride 8 with the skip decoder, REFERENCE.md), the same losses (seg cross-entropy, smooth-L1
on vectors, lambda * DPVL) and Adam, timed per training step on the CPU, in fp32 and in bf16
autocast with channels_last (--modes). With --compare it also runs `BINARY bench train` for the
same settings and mode in this one run and prints the ratios and both processes' peak memory.

Needs torch (.venv after scripts/setup.sh).
"""
import argparse
import json
import resource
import subprocess
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride, dilation):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, dilation, dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, dilation, dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


def layer(cin, cout, stride, dilation):
    return nn.Sequential(BasicBlock(cin, cout, stride, dilation), BasicBlock(cout, cout, 1, dilation))


def stage(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.LeakyReLU(0.1, True))


class PVNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.layer1 = layer(64, 64, 1, 1)
        self.layer2 = layer(64, 128, 2, 1)
        self.layer3 = layer(128, 256, 1, 2)
        self.layer4 = layer(256, 512, 1, 4)
        self.fc = nn.Sequential(nn.Conv2d(512, 256, 3, 1, 1, bias=False), nn.BatchNorm2d(256), nn.ReLU(True))
        self.conv8s = stage(384, 128)
        self.conv4s = stage(192, 64)
        self.conv2s = stage(128, 32)
        self.convraw = nn.Sequential(nn.Conv2d(35, 32, 3, 1, 1, bias=False), nn.BatchNorm2d(32), nn.LeakyReLU(0.1, True), nn.Conv2d(32, 20, 1, 1))
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, image):
        x = (image - self.mean) / self.std
        x2s = F.relu(self.bn1(self.conv1(x)))
        x4s = self.layer1(F.max_pool2d(x2s, 3, 2, 1))
        x8s = self.layer2(x4s)
        xfc = self.fc(self.layer4(self.layer3(x8s)))
        up = lambda t: F.interpolate(t, scale_factor=2, mode="bilinear", align_corners=True)
        fm = up(self.conv8s(torch.cat([xfc, x8s], 1)))
        fm = up(self.conv4s(torch.cat([fm, x4s], 1)))
        fm = up(self.conv2s(torch.cat([fm, x2s], 1)))
        out = self.convraw(torch.cat([fm, x], 1))
        return out[:, :2], out[:, 2:]


def losses(seg, ver, mask, vectors, kps, lam):
    seg_loss = F.cross_entropy(seg, mask.long())
    w = mask[:, None]
    n = w.sum().clamp(min=1)
    vec_loss = F.smooth_l1_loss(ver * w, vectors * w, reduction="sum", beta=1.0) / n / ver.shape[1]
    b, c, h, wd = ver.shape
    v = ver.view(b, c // 2, 2, h, wd)
    vx, vy = v[:, :, 0], v[:, :, 1]
    px = (torch.arange(wd, dtype=ver.dtype) + 0.5).view(1, 1, 1, wd)
    py = (torch.arange(h, dtype=ver.dtype) + 0.5).view(1, 1, h, 1)
    kx, ky = kps[..., 0].view(b, -1, 1, 1), kps[..., 1].view(b, -1, 1, 1)
    d = (vy * kx - vx * ky + vx * py - vy * px).abs() / (vx * vx + vy * vy + 1e-12).sqrt()
    pv = F.smooth_l1_loss(d * w, torch.zeros_like(d), reduction="sum", beta=1.0) / n / ver.shape[1]
    return seg_loss + vec_loss + lam * pv


def batch(b, h, w):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(b, 3, h, w, generator=g)
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    mask = (((xx - w / 2) / (w / 4)) ** 2 + ((yy - h / 2) / (h / 4)) ** 2 < 1).float().expand(b, h, w).contiguous()
    kps = torch.rand(b, 9, 2, generator=g) * torch.tensor([w, h])
    vectors = torch.randn(b, 18, h, w, generator=g) * mask[:, None]
    return images, mask, vectors, kps


def time_torch(b, h, w, steps, warmup, precision="fp32", channels_last=False):
    """Median ms per training step. bf16 is autocast around the forward pass, and the losses
    in fp32 on its outputs (the policy dpvl follows)."""
    torch.manual_seed(0)
    net = PVNet()
    images, mask, vectors, kps = batch(b, h, w)
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
        images = images.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        opt.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            seg, ver = net(images)
        loss = losses(seg.float(), ver.float(), mask, vectors, kps, 1e-3)
        loss.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2] * 1e3, sum(p.numel() for p in net.parameters())


def time_forward(h, w, runs, warmup, precision="fp32", channels_last=False):
    torch.manual_seed(0)
    net = PVNet().eval()
    x = torch.rand(1, 3, h, w)
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    times = []
    with torch.no_grad():
        for i in range(warmup + runs):
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                seg, ver = net(x)
            seg.float().argmax(1)
            ver.float()  # the vectors too, in fp32: voting needs them
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2] * 1e3


def parse_modes(text):
    """'fp32,bf16-cl' -> [('fp32', False), ('bf16', True)]: precision, channels-last."""
    modes = []
    for m in text.split(","):
        p, _, cl = m.partition("-")
        if p not in ("fp32", "bf16") or cl not in ("", "cl"):
            raise SystemExit(f"--modes: '{m}' is not fp32, fp32-cl, bf16 or bf16-cl")
        modes.append((p, cl == "cl"))
    return modes


def mode_name(p, cl):
    return p + (" + channels_last" if cl else ", NCHW")


def dpvl_flags(p, cl):
    return ["--precision", p] + ([] if cl else ["--nchw"])


def forward_main(args):
    """Inference latency: PyTorch's forward of the same network in each mode, and dpvl's three
    stages (`BINARY bench predict`) in the same mode, in the same run."""
    h, w = map(int, args.forward.split("x"))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.forward}, median of {args.steps} after {args.warmup}")
    for p, cl in parse_modes(args.modes):
        torch_ms = time_forward(h, w, args.steps, args.warmup, p, cl)
        line = f"{mode_name(p, cl)}: PyTorch forward (eval, no_grad, + argmax, outputs in fp32) {torch_ms:.1f} ms"
        if args.compare:
            cmd = [args.compare, "bench", "predict", "--runs", str(args.steps), "--warmup", str(args.warmup), "--json"] + dpvl_flags(p, cl)
            if args.checkpoint:
                cmd += ["--checkpoint", args.checkpoint, "--image", args.image]
            ours = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            line += (f"; dpvl ({'trained checkpoint' if ours['trained'] else 'random weights'}, {ours['width']}x{ours['height']}, "
                     f"{ours['foreground_pixels']} object pixels): network {ours['network_ms']:.1f} ms (ratio to PyTorch "
                     f"{ours['network_ms'] / torch_ms:.3f}), voting {ours['voting_ms']:.2f} ms, PnP {ours['pnp_ms']:.3f} ms, "
                     f"total {ours['total_ms']:.1f} ms")
        print(line, flush=True)
    if args.compare:
        print("PVNet's reported: network 27 ms + voting 14 ms + PnP 1.6 ms = 42.6 ms (GTX 1080 Ti, CUDA voting)")
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--sizes", default="128x128,256x256")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--modes", default="fp32,bf16-cl",
                    help="comma-separated: fp32, fp32-cl, bf16, bf16-cl (bf16 is autocast; -cl is channels_last)")
    ap.add_argument("--compare", metavar="BINARY")
    ap.add_argument("--forward", metavar="HxW", help="time inference at this size instead of training")
    ap.add_argument("--checkpoint", help="with --forward --compare: a dpvl checkpoint ...")
    ap.add_argument("--image", help="... and an image, to time the real pipeline")
    args = ap.parse_args()
    if args.forward:
        return forward_main(args)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, median of {args.steps} steps after {args.warmup}")
    for size in args.sizes.split(","):
        h, w = map(int, size.split("x"))
        ours_by_mode = {}
        for p, cl in parse_modes(args.modes):
            ms, params = time_torch(args.batch, h, w, args.steps, args.warmup, p, cl)
            line = f"{size}, {mode_name(p, cl)}: PyTorch {ms:.0f} ms/step ({args.batch * 1e3 / ms:.1f} samples/s, {params} parameters)"
            if args.compare:
                before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
                out = subprocess.run([args.compare, "bench", "train", "--batch", str(args.batch), "--size", size,
                                      "--steps", str(args.steps), "--warmup", str(args.warmup), "--json"] + dpvl_flags(p, cl),
                                     check=True, capture_output=True, text=True)
                ours = json.loads(out.stdout)
                ours_by_mode[(p, cl)] = ours["ms_per_step"]
                peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
                line += (f"; dpvl (tch) {ours['ms_per_step']:.0f} ms/step ({ours['samples_per_s']:.1f} samples/s), "
                         f"ratio {ours['ms_per_step'] / ms:.3f}; peak RSS: dpvl {max(peak, before) / 1024:.0f} MB")
            print(line, flush=True)
        fp32 = [v for (p, _), v in ours_by_mode.items() if p == "fp32"]
        bf16 = [v for (p, _), v in ours_by_mode.items() if p == "bf16"]
        if fp32 and bf16:
            print(f"{size}: dpvl's fastest bf16 step / its fastest fp32 step = {min(bf16) / min(fp32):.3f}", flush=True)
    print(f"peak RSS of this PyTorch process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
