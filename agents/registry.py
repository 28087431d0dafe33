"""The one place a network config becomes a network: AION's own or a Table 2 baseline.

networks.py defines AION's networks and the pieces the baselines reuse, baselines.py the baselines;
this module sits above both, so neither imports the other back.
"""

from __future__ import annotations

from .baselines import BUILDERS
from .networks import AionNet, NetConfig, PolicyNet


def make_net(cfg: NetConfig) -> PolicyNet:
    """The network a config names: AionNet, or one of the baselines (same forward signature)."""
    if cfg.arch == "aion":
        return AionNet(cfg)
    if cfg.arch not in BUILDERS:
        raise ValueError(f"arch {cfg.arch!r} unknown; valid: {['aion', *BUILDERS]}")
    return BUILDERS[cfg.arch](cfg)
