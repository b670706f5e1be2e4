"""CMG-Net training speed (prints figures; ``--json`` one object).

Samples per second of full training steps (forward, loss, backward, Adam) on random unit-ball
patches, and efficiency = 3 × nominal forward GFLOP × samples/s ÷ the fp32 GFLOPS of a 4096² matmul
in the same run (backward counted as 2× forward). Reference: the authors' implementation trains
the paper preset at about 0.36 samples/s on this 2-core machine (batch 32, fp32).

``--against REV``: before/after in one run. The package as it is at git revision REV is exported
to a temporary folder and both versions are timed in alternating child processes (``--rounds``
each, medians reported with their ratio), so that a change in the machine's load hits both.

    python benchmarks/train_speed.py [--presets paper,fast] [--batch 32] [--steps 3] [--json]
    python benchmarks/train_speed.py --presets fast --against HEAD~1 [--rounds 3]
    python benchmarks/train_speed.py --presets fast --bf16 3      # fp32 against bf16 autocast, alternating
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
PACKAGE_DIRS = {"models": "models", "stages": "stages"}  # setup.cfg package_dir, under cmgpipe/


def measure(presets, batch: int, steps: int, bf16_rounds: int = 0) -> dict:
    """{preset_samples_per_s, preset_efficiency, ...} of the cmgpipe that Python imports. ``bf16_rounds``
    > 0: each preset is also trained with its forward under bf16 autocast (as ``cmgpipe train --precision
    bf16``), fp32 and bf16 alternating that many rounds; medians and their ratio (``preset_bf16_speedup``)."""
    sys.path.insert(0, str(HERE))  # the sibling benchmark script
    from cmgnet_speed import matmul_gflops, nominal_gflop

    from cmgpipe.models.cmgnet.config import get_preset
    from cmgpipe.models.cmgnet.loss import cmgnet_loss
    from cmgpipe.models.cmgnet.network import CMGNet
    from cmgpipe.models.cmgnet.runtime import tune_allocator

    torch.manual_seed(0)
    tune_allocator()  # as the Trainer does
    res = {"matmul_gflops": matmul_gflops(), "batch": batch}
    for preset in presets:
        cfg = get_preset(preset)
        model = CMGNet(cfg)
        g = nominal_gflop(model.eval())
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        x = torch.randn(batch, cfg.patch_size, 3)
        x[:, 0] = 0
        x = x / x.norm(dim=-1).amax(1)[:, None, None]
        t = torch.nn.functional.normalize(torch.randn(batch, 3), dim=-1)

        def step(bf16: bool):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                n, w, r = model(x)
            loss = cmgnet_loss(n.float(), w.float(), r.float(), t, x)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        def rate(bf16: bool) -> float:
            step(bf16)
            t0 = time.perf_counter()
            for _ in range(steps):
                step(bf16)
            return batch * steps / (time.perf_counter() - t0)

        if bf16_rounds:
            pairs = [(rate(False), rate(True)) for _ in range(bf16_rounds)]
            sps = statistics.median(a for a, _ in pairs)
            res[f"{preset}_bf16_samples_per_s"] = statistics.median(b for _, b in pairs)
            res[f"{preset}_bf16_speedup"] = res[f"{preset}_bf16_samples_per_s"] / sps
            res[f"{preset}_rounds_fp32_bf16"] = [(round(a, 1), round(b, 1)) for a, b in pairs]
        else:
            sps = rate(False)
        res[f"{preset}_samples_per_s"] = sps
        res[f"{preset}_efficiency"] = 3 * g * sps / res["matmul_gflops"]
        if preset == "paper":
            res["paper_speedup_vs_authors"] = sps / 0.36
    return res


def export_revision(rev: str, folder: Path) -> Path:
    """Export REV's tree into ``folder`` and lay out its import name: returns a directory that, put
    first on PYTHONPATH, makes ``import cmgpipe`` load REV's code (pipeline/ as cmgpipe, with
    models/ and stages/ under it, as setup.cfg maps them)."""
    archive = folder / "rev.tar"
    subprocess.run(["git", "-C", str(REPO), "archive", "-o", str(archive), rev], check=True)
    tree = folder / "tree"
    with tarfile.open(archive) as tf:
        tf.extractall(tree, filter="data")
    root = folder / "import"
    pkg = root / "cmgpipe"
    pkg.mkdir(parents=True)
    for entry in (tree / "pipeline").iterdir():
        (pkg / entry.name).symlink_to(entry)
    for name, src in PACKAGE_DIRS.items():
        (pkg / name).symlink_to(tree / src)
    return root


def child(args, pythonpath=None) -> dict:
    """One measurement in a fresh process, importing cmgpipe from ``pythonpath`` when given."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath)] + [p for p in [env.get("PYTHONPATH")] if p])
    cmd = [sys.executable, str(Path(__file__).resolve()), "--presets", args.presets]
    cmd += ["--batch", str(args.batch), "--steps", str(args.steps), "--json"]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def compare(args) -> dict:
    """Alternate current / REV measurements ``args.rounds`` times; medians and ratios."""
    presets = args.presets.split(",")
    runs = {"current": [], args.against: []}
    with tempfile.TemporaryDirectory() as tmp:
        root = export_revision(args.against, Path(tmp))
        for _ in range(args.rounds):
            runs["current"].append(child(args))
            runs[args.against].append(child(args, root))
    res = {"against": args.against, "rounds": args.rounds, "batch": args.batch}
    for p in presets:
        key = f"{p}_samples_per_s"
        now = statistics.median(r[key] for r in runs["current"])
        before = statistics.median(r[key] for r in runs[args.against])
        res[f"{p}_samples_per_s_before"] = before
        res[f"{p}_samples_per_s_after"] = now
        res[f"{p}_speedup"] = now / before
        res[f"{p}_samples_per_s_rounds"] = {k: [round(r[key], 2) for r in v] for k, v in runs.items()}
    res["matmul_gflops_median"] = statistics.median(r["matmul_gflops"] for v in runs.values() for r in v)
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="paper,fast")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--against", metavar="REV", help="also time git revision REV, alternating")
    ap.add_argument("--rounds", type=int, default=3, help="with --against: measurements of each")
    ap.add_argument("--bf16", type=int, default=0, metavar="ROUNDS", help="also bf16 autocast, alternating")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = compare(a) if a.against else measure(a.presets.split(","), a.batch, a.steps, a.bf16)
    print(json.dumps(res) if a.json else "\n".join(f"{k}: {fmt(v)}" for k, v in res.items()))


def fmt(v):
    return f"{v:.4g}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    main()
