"""The native CPU kernels (models/cmgnet/native_kernels.c) against the PyTorch-only paths.

For each preset: the four kNN queries of one Encoder forward over a batch of random surface patches
(milliseconds, best of 5, native kernel vs PyTorch distances + top-k), then the whole model in fp32
and bf16 (patches/s, best of 3) with every native kernel on and off (``CMGNet.set_native``),
measured alternately in one run.

    python benchmarks/native_speed.py [--json]
"""

from __future__ import annotations

import argparse
import json
import time


def best(fn, reps: int) -> float:
    fn()
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out)


def patches(b: int, n: int, seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(b, n, 2, generator=g) * 2 - 1
    z = 0.3 * torch.sin(3 * uv[..., :1]) * uv[..., 1:] + 0.01 * torch.randn(b, n, 1, generator=g)
    p = torch.cat([uv, z], -1)
    return p / p.norm(dim=-1).amax(1)[:, None, None]


def queries(cfg):
    c = cfg.point_counts
    k_all = max(cfg.knn_small, cfg.knn_large, cfg.decoder_k - 1, cfg.hier_k[0])
    return [(c[0], c[0], k_all + 1, True)] + [(c[h + 1], c[h], cfg.hier_k[h], False) for h in (1, 2, 3)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    import torch

    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.inference import _autocast
    from cmgpipe.models.cmgnet.native import native_library
    from cmgpipe.models.cmgnet.neighbours import PatchNeighbours
    from cmgpipe.models.cmgnet.network import CMGNet
    from cmgpipe.models.cmgnet.runtime import tune_allocator

    tune_allocator()
    if native_library() is None:
        raise SystemExit("native kernels unavailable (no C compiler?)")
    res = {"threads": torch.get_num_threads()}
    for preset, batch in (("paper", 16), ("fast", 256)):
        cfg = get_preset(preset)
        p = patches(batch, cfg.patch_size)

        def run(native):
            knn = PatchNeighbours(p, native=native)
            for q in queries(cfg):
                knn(*q)

        t_torch, t_native = best(lambda: run(False), 5), best(lambda: run(True), 5)
        res[f"{preset}_knn_ms_torch"], res[f"{preset}_knn_ms_native"] = 1e3 * t_torch, 1e3 * t_native
        torch.manual_seed(0)
        model = CMGNet(cfg).eval()
        for prec in ("fp32", "bf16"):
            rates = {}
            with torch.inference_mode(), _autocast(torch.device("cpu"), prec):
                for native in (False, True, False, True):
                    model.set_native(native)
                    rates[native] = max(rates.get(native, 0.0), batch / best(lambda: model(p), 3))
            res[f"{preset}_{prec}_patches_per_s_pytorch_only"] = rates[False]
            res[f"{preset}_{prec}_patches_per_s_native"] = rates[True]
        if not a.json:
            print(
                f"{preset} batch {batch}: kNN of one forward {1e3 * t_torch:7.1f} ms PyTorch, "
                f"{1e3 * t_native:6.1f} ms native ({t_torch / t_native:.1f}x)"
            )
            for prec in ("fp32", "bf16"):
                r0 = res[f"{preset}_{prec}_patches_per_s_pytorch_only"]
                r1 = res[f"{preset}_{prec}_patches_per_s_native"]
                print(f"  model {prec}: {r0:7.1f} patches/s PyTorch only, {r1:7.1f} native ({r1 / r0:.2f}x)")
    if a.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
