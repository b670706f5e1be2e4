"""Why bf16 does not double CMG-Net's CPU speed: where the time goes, per precision.

Prints (1) GEMM vs other time of one ``paper`` forward (torch.profiler, batch 16), fp32 and bf16
autocast, with the bound Amdahl's law puts on bf16 (fp32 time ÷ its non-GEMM part); (2) matmul
GFLOPS fp32 vs bf16 on this CPU; (3) the same elementwise kernels on fp32 and bf16 tensors.
The profiler does not see the native CPU kernels (ctypes calls, ``models/cmgnet/native.py``): the
wall time per batch minus the profiled time is theirs (plus Python overhead), printed as well.

    python benchmarks/bf16_breakdown.py [--batch 16] [--threads 0]
"""

from __future__ import annotations

import argparse
import time

GEMMS = {
    "aten::mm",
    "aten::addmm",
    "aten::addmm_",
    "aten::bmm",
    "aten::baddbmm",
    "mkldnn::_linear_pointwise",
}  # the last: fused_linear (GEMM + bias + ReLU)


def _seconds(fn, reps: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps


def profile_forward(model, x, precision: str):
    """(gemm seconds, total seconds, patches per s) of one forward, self CPU time per op."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from cmgpipe.models.cmgnet.inference import _autocast

    with torch.inference_mode(), _autocast(torch.device("cpu"), precision):
        rate = x.shape[0] / _seconds(lambda: model(x), 3)
        with profile(activities=[ProfilerActivity.CPU]) as p:
            model(x)
    ev = p.key_averages()
    total = sum(e.self_cpu_time_total for e in ev) / 1e6
    gemm = sum(e.self_cpu_time_total for e in ev if e.key in GEMMS) / 1e6
    return gemm, total, rate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()

    import torch

    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.network import CMGNet
    from cmgpipe.models.cmgnet.runtime import tune_allocator

    tune_allocator()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = CMGNet(get_preset("paper")).eval()
    x = torch.randn(a.batch, model.cfg.patch_size, 3)
    x = x / x.norm(dim=-1).amax(1)[:, None, None]
    print(f"paper preset, batch {a.batch}, {torch.get_num_threads()} threads")
    res = {}
    for prec in ("fp32", "bf16"):
        gemm, total, rate = profile_forward(model, x, prec)
        res[prec] = rate
        print(
            f"  {prec}: {rate:6.2f} patches/s; profiled {total * 1e3:6.1f} ms, GEMMs {gemm * 1e3:6.1f} ms "
            f"({gemm / total:.0%}), other {(total - gemm) * 1e3:6.1f} ms; "
            f"wall {x.shape[0] / rate * 1e3:6.1f} ms "
            f"(the difference: native kernels and Python)"
        )
        if prec == "fp32":
            print(
                f"        bf16 speed-up bound if GEMMs cost nothing and the rest stayed fp32-fast: "
                f"{total / (total - gemm):.2f}x"
            )
    print(f"  measured bf16 / fp32: {res['bf16'] / res['fp32']:.2f}x")

    print("matmul (GFLOPS):")
    for n, k, m in ((238_592, 64, 256), (52_736, 128, 128), (2048, 2048, 2048)):
        row = []
        for dt in (torch.float32, torch.bfloat16):
            p, q = torch.randn(n, k, dtype=dt), torch.randn(k, m, dtype=dt)
            row.append(2 * n * k * m / _seconds(lambda: p @ q, 5) / 1e9)
        print(f"  ({n}×{k})·({k}×{m}): fp32 {row[0]:7.1f}  bf16 {row[1]:7.1f}  ({row[1] / row[0]:.1f}x)")

    print("elementwise on 16M elements, in place (ms):")
    f32 = torch.randn(1 << 24)
    b16, other32 = f32.bfloat16(), torch.randn(1 << 24)
    other16 = other32.bfloat16()
    kernels = {
        "relu_": lambda t, u: t.relu_(),
        "add_": lambda t, u: t.add_(u),
        "max over 16": lambda t, u: t.view(-1, 16, 64).amax(1),
    }
    for name, fn in kernels.items():
        t32 = _seconds(lambda: fn(f32, other32), 10) * 1e3
        t16 = _seconds(lambda: fn(b16, other16), 10) * 1e3
        print(f"  {name:12s} fp32 {t32:6.2f}  bf16 {t16:6.2f}  (bf16 {t16 / t32:.1f}x the time)")
    buf = torch.empty(1 << 24, dtype=torch.bfloat16)
    print(f"  cast fp32→bf16 into a buffer: {_seconds(lambda: buf.copy_(f32), 10) * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
