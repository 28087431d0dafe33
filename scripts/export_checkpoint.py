"""Strip a training checkpoint to what a policy needs (weights, network config, steps, training config, imitation warm start).

    python scripts/export_checkpoint.py runs/train-g/checkpoint.pt checkpoints/aion-g.pt
    python scripts/export_checkpoint.py --half runs/train-basemodel/checkpoint.pt checkpoints/basemodel.pt

``--half`` stores float weights as float16 (half the file; loading casts them back to float32).
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path, help="training checkpoint (agents.train)")
    ap.add_argument("dst", type=Path, help="policy checkpoint to write")
    ap.add_argument("--half", action="store_true", help="store float weights as float16")
    args = ap.parse_args()
    data = torch.load(args.src, map_location="cpu", weights_only=True)
    slim = {k: data[k] for k in ("model", "net", "steps", "train", "imitation") if k in data}
    if args.half:
        slim["model"] = {k: v.half() if v.is_floating_point() else v for k, v in slim["model"].items()}
    args.dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.dst.parent, suffix=".tmp")
    os.close(fd)
    torch.save(slim, tmp)
    os.chmod(tmp, 0o644)
    os.replace(tmp, args.dst)
    print(f"wrote {args.dst} ({args.dst.stat().st_size / 1e6:.1f} MB, {slim['steps']} training steps)")


if __name__ == "__main__":
    main()
