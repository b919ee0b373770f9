#!/usr/bin/env python3
"""PyTorch's side of the network parity test (crates/dpvl-net/tests/torch_parity.rs).

The test writes one safetensors file: dpvl's weights (`model.*`), an input batch with its
targets, and what dpvl computed from them: the outputs in eval and in train mode, the loss of
one training step's forward pass, every parameter's gradient from its backward pass (`grad.*`)
and the BN running statistics that forward pass left (`after.*`). This script loads the
weights by name into `bench/pvnet_torch.py`'s network, does the same, and prints one JSON
object: for each quantity, the largest absolute difference over the largest absolute value of
PyTorch's result. The Rust test decides what passes.

The reference is `pvnet_torch.py`, the project's own port of PVNet (network and losses with
clean-pvnet's normalisation). It checks that dpvl computes what that port computes: a
misreading of PVNet shared by both would pass.

Reads safetensors by hand (the header and raw little-endian data), so it needs torch alone.
"""
import json
import os
import struct
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pvnet_torch import PVNet, losses  # noqa: E402

DTYPES = {"F32": torch.float32, "F64": torch.float64, "I64": torch.int64, "U8": torch.uint8}


def read_safetensors(path):
    with open(path, "rb") as f:
        data = bytearray(f.read())
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    base = 8 + n
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        lo, hi = info["data_offsets"]
        dtype = DTYPES[info["dtype"]]
        count = (hi - lo) // torch.tensor([], dtype=dtype).element_size()
        t = torch.frombuffer(data, dtype=dtype, count=count, offset=base + lo) if count else torch.empty(0, dtype=dtype)
        out[name] = t.clone().reshape(info["shape"])
    return out


def torch_name(dpvl_name):
    """dpvl's variable names are PVNet's: `resnet18_8s.` is the backbone, which the
    reference network holds at its top level."""
    return dpvl_name.removeprefix("resnet18_8s.")


def rel(ours, theirs):
    # Same shape, not merely broadcastable: a [1] against a [] or a missing batch would hide.
    if tuple(ours.shape) != tuple(theirs.shape):
        raise SystemExit(f"shapes differ: dpvl {tuple(ours.shape)}, PyTorch {tuple(theirs.shape)}")
    scale = theirs.abs().max().item()
    return (ours.double() - theirs.double()).abs().max().item() / max(scale, 1e-30)


def main():
    torch.manual_seed(0)
    torch.use_deterministic_algorithms(True)
    t = read_safetensors(sys.argv[1])
    net = PVNet()
    state = {torch_name(k[len("model."):]): v for k, v in t.items() if k.startswith("model.")}
    missing, unexpected = net.load_state_dict(state, strict=False)
    # The input normalisation constants are buffers here and constants in dpvl, and BN's
    # batch counters have no counterpart: nothing else may be missing.
    missing = [m for m in missing if m not in ("mean", "std") and not m.endswith("num_batches_tracked")]
    if missing or unexpected:
        print(json.dumps({"error": f"names do not match: missing {missing}, unexpected {unexpected}"}))
        return 1
    x, masks, vectors, kps = t["input"], t["masks"].float(), t["vectors"], t["keypoints"]
    lam = t["lambda"].item()
    report = {}
    net.eval()
    with torch.no_grad():
        seg, ver = net(x)
    report["eval.seg"] = rel(t["eval.seg"], seg)
    report["eval.vectors"] = rel(t["eval.vectors"], ver)
    net.train()
    seg, ver = net(x)
    loss = losses(seg, ver, masks, vectors, kps, lam)
    loss.backward()
    report["train.seg"] = rel(t["train.seg"], seg.detach())
    report["train.vectors"] = rel(t["train.vectors"], ver.detach())
    report["loss"] = rel(t["loss"], loss.detach().reshape(t["loss"].shape))
    params = dict(net.named_parameters())
    buffers = dict(net.named_buffers())
    grads, stats = {}, {}
    for k, v in t.items():
        if k.startswith("grad."):
            grads[k] = rel(v, params[torch_name(k[len("grad."):])].grad)
        elif k.startswith("after."):
            stats[k] = rel(v, buffers[torch_name(k[len("after."):])])
    worst = lambda d: max(d.items(), key=lambda kv: kv[1])
    report["gradients"] = len(grads)
    report["worst_gradient"], report["gradient"] = worst(grads)
    report["statistics"] = len(stats)
    report["worst_statistic"], report["statistic"] = worst(stats)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
