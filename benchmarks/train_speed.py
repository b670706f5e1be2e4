"""CMG-Net training speed (prints figures; ``--json`` one object).

Samples per second of full training steps (forward, loss, backward, Adam) on random unit-ball
patches, and efficiency = 3 × nominal forward GFLOP × samples/s ÷ the fp32 GFLOPS of a 4096² matmul
in the same run (backward counted as 2× forward). Reference: the authors' implementation trains
the paper preset at about 0.36 samples/s on this 2-core machine (batch 32, fp32).

    python benchmarks/train_speed.py [--presets paper,fast] [--batch 32] [--steps 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="paper,fast")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling benchmark script
    from cmgnet_speed import matmul_gflops, nominal_gflop

    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.loss import cmgnet_loss
    from cmgpipe.models.cmgnet.network import CMGNet
    from cmgpipe.models.cmgnet.runtime import tune_allocator

    torch.manual_seed(0)
    tune_allocator()  # as the Trainer does
    res = {"matmul_gflops": matmul_gflops(), "batch": a.batch}
    for preset in a.presets.split(","):
        cfg = get_preset(preset)
        model = CMGNet(cfg)
        g = nominal_gflop(model.eval())
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        x = torch.randn(a.batch, cfg.patch_size, 3)
        x[:, 0] = 0
        x = x / x.norm(dim=-1).amax(1)[:, None, None]
        t = torch.nn.functional.normalize(torch.randn(a.batch, 3), dim=-1)

        def step():
            n, w, r = model(x)
            loss = cmgnet_loss(n, w, r, t, x)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        step()
        t0 = time.perf_counter()
        for _ in range(a.steps):
            step()
        sps = a.batch * a.steps / (time.perf_counter() - t0)
        res[f"{preset}_samples_per_s"] = sps
        res[f"{preset}_efficiency"] = 3 * g * sps / res["matmul_gflops"]
        if preset == "paper":
            res["paper_speedup_vs_authors"] = sps / 0.36
    print(json.dumps(res) if a.json else "\n".join(f"{k}: {v:.4g}" for k, v in res.items()))


if __name__ == "__main__":
    main()
