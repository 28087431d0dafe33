"""Latency monitor: per-hop and end-to-end latency from the stamps the messages carry.

    python -m services.monitor --duration-s 30 --out runs/monitor

Hops, joined by the frame's sequence number: capture -> features published,
capture -> action published, capture -> first setpoint of that action on the
MAVLink wire (end to end). Writes JSON (percentiles) and CSV (samples), with
flight control's shield interventions by kind (from its Health).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.files import write_text
from aion_msgs import Action, Features, Health, VelocitySetpoint
from aion_msgs import keys as K

from .common import Node, ServiceConfig, run_main

HOPS = ("frame_to_features", "frame_to_action", "frame_to_setpoint")


def percentiles(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {"n": 0, "p50": float("nan"), "p90": float("nan"), "p99": float("nan"), "max": float("nan")}
    a = np.asarray(xs)
    return {"n": len(xs), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


VETO_COUNTS = ("vetoes", "false_vetoes", "needless_vetoes")
"""The sim judge's shield counters (services.sim._judge_veto), without their ``shield_`` prefix."""


def veto_shares(counts: dict) -> str:
    """The judge's veto counts as one phrase: how many, and the false and needless shares."""
    vetoes, false, needless = (int(counts.get(k, 0)) for k in VETO_COUNTS)
    share = 100 / max(vetoes, 1)
    return (f"false vetoes {false} of {vetoes} ({false * share:.1f} %: the asked setpoint, held a whole hold, would have touched "
            f"nothing), needless {needless} ({needless * share:.1f} %: nor would the stop after it)")


@dataclass
class LatencyMonitor:
    """Subscribes to features, actions and setpoints; call :meth:`poll` often."""

    node: Node
    samples: dict[str, list[tuple[int, float]]] = field(default_factory=lambda: {h: [] for h in HOPS})
    _seen_setpoint: set[tuple[str, int]] = field(default_factory=set)
    actions: int = 0

    def __post_init__(self) -> None:
        ns = self.node.cfg.ns
        self.features = self.node.subscribe(K.features(ns), Features, latest=False)
        self.action_in = self.node.subscribe(K.actions(ns), Action, latest=False)
        self.setpoints = self.node.subscribe(K.setpoints(ns), VelocitySetpoint, latest=False)
        self.flight_health = self.node.subscribe(K.health("flight_control", "*", ns), Health, latest=False)
        self.flight_counters: dict[str, dict[str, int]] = {}
        """Per flight-control instance, the counters of its latest Health."""

    def shield(self) -> dict[str, int]:
        """Interventions by kind (services.shield.KINDS, one per kind per action) and limited setpoints, over every
        flight-control instance heard."""
        out: dict[str, int] = {}
        for counters in self.flight_counters.values():
            for k, v in counters.items():
                if k.startswith("shield_"):
                    out[k.removeprefix("shield_")] = out.get(k.removeprefix("shield_"), 0) + v
        return out

    def poll(self) -> None:
        for h in self.flight_health.poll():
            self.flight_counters[h.instance] = dict(h.counters)
        for f in self.features.poll():
            self.samples["frame_to_features"].append((f.frame_seq, (f.header.stamp_ns - f.frame_stamp_ns) / 1e6))
        for a in self.action_in.poll():
            self.actions += 1
            self.samples["frame_to_action"].append((a.frame_seq, (a.header.stamp_ns - a.frame_stamp_ns) / 1e6))
        for s in self.setpoints.poll():
            key = (s.header.source, s.frame_seq)
            if key not in self._seen_setpoint:  # the first setpoint that carries this frame's action
                self._seen_setpoint.add(key)
                self.samples["frame_to_setpoint"].append((s.frame_seq, (s.header.stamp_ns - s.frame_stamp_ns) / 1e6))

    def reset(self) -> None:
        self.samples = {h: [] for h in HOPS}
        self._seen_setpoint.clear()
        self.actions = 0

    def summary(self) -> dict[str, dict[str, float]]:
        out = {h: percentiles([v for _, v in self.samples[h]]) for h in HOPS}
        out["drops"] = {k: float(v) for k, v in self.node.counters.items() if "drop" in k or "superseded" in k}
        out["shield"] = {k: float(v) for k, v in self.shield().items()}
        return out

    def write(self, out_dir: Path, stem: str = "latency") -> tuple[Path, Path]:
        out_dir.mkdir(parents=True, exist_ok=True)
        js, cs = out_dir / f"{stem}.json", out_dir / f"{stem}.csv"
        write_text(js, json.dumps(self.summary(), indent=2))
        rows = ["hop,frame_seq,latency_ms"] + [f"{h},{seq},{v:.3f}" for h in HOPS for seq, v in self.samples[h]]
        write_text(cs, "\n".join(rows) + "\n")
        return js, cs


@dataclass
class MonitorConfig(ServiceConfig):
    duration_s: float = 30.0
    """How long to listen."""
    out: str = "runs/monitor"
    """Output folder for latency.json and latency.csv."""


def main(cfg: MonitorConfig) -> None:
    with Node("monitor", cfg) as node:
        mon = LatencyMonitor(node)
        t_end = time.monotonic() + cfg.duration_s
        for _ in node.loop(0.01):
            mon.poll()
            if time.monotonic() > t_end:
                break
        js, cs = mon.write(Path(cfg.out))
        print(json.dumps(mon.summary(), indent=2))
        print(f"wrote {js} and {cs}")


if __name__ == "__main__":
    run_main(main, MonitorConfig, "python -m services.monitor", __doc__ or "")

