"""Regenerate agents/data/class_embeddings.npz from the offline MiniLM model.

    python scripts/make_embeddings.py [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from agents.text import STRUCTURE_NAME, TABLE_PATH, embed_live
from sim.catalog import CLASS_NAMES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=TABLE_PATH, help="output .npz (default: %(default)s)")
    args = ap.parse_args()
    names = [*CLASS_NAMES, STRUCTURE_NAME]
    vecs = embed_live(names)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=args.out.parent)
    os.close(fd)
    np.savez_compressed(tmp, names=np.array(names), vectors=vecs.astype(np.float16))
    os.chmod(tmp, 0o644)
    os.replace(tmp, args.out)  # atomic
    print(f"wrote {len(names)} embeddings of dim {vecs.shape[1]} to {args.out}")


if __name__ == "__main__":
    main()
