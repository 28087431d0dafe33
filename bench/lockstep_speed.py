"""How much faster than real time the four-process stack flies in lockstep (sim clock).

    python bench/lockstep_speed.py [--repeats 3] [--steps 30] [--delay-ms 200]

With ``--clock sim`` the simulator advances its clock only when the policy
has answered, so injected latency costs no flight time and an episode can
run faster than the wall clock. Each repeat starts the real stack, flies one
seeded episode with the policy's latency injected (the setting of the lockstep
test in tests/test_stack.py) and divides the simulated seconds (steps x the
0.5 s action hold) by the wall seconds from reset to result; start-up is
reported apart. Reference: a real-time factor of at least 1. The last line is
machine-readable.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from aion_msgs import EpisodeCommand
from services.stack import Stack, StackSpec
from sim.drone import ACTION_HOLD_S

SCENE, TARGET, SEED = "Beechwood", "Laptop", 5
REF_REALTIME_FACTOR = 1.0


def one_episode(log_dir: Path, steps: int, delay_ms: float) -> tuple[float, float, int]:
    """(start-up wall s, episode wall s, steps flown) for one lockstep episode."""
    policy_args = ["--inject-delay-ms", str(delay_ms), "--inject-jitter-ms", "20", "--inject-seed", "3"]
    t0 = time.monotonic()
    with Stack(StackSpec(clock="sim", log_dir=log_dir, extra={"policy": policy_args})) as st:
        assert st.node is not None
        waiter = st.results()
        t1 = time.monotonic()
        ack = st.command(EpisodeCommand(header=st.node.header("c"), command="reset", scene_id=SCENE, target_class=TARGET, seed=SEED, max_steps=steps))
        res = waiter.wait(ack.episode_id, 30 + steps * 5)
        t2 = time.monotonic()
    return t1 - t0, t2 - t1, res.steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="stack starts, one episode each; medians reported (default %(default)s)")
    ap.add_argument("--steps", type=int, default=30, help="episode step limit (default %(default)s)")
    ap.add_argument("--delay-ms", type=float, default=200.0, help="latency injected into the policy (default %(default)s)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            startup_s, wall_s, steps = one_episode(Path(tmp) / f"logs{i}", args.steps, args.delay_ms)
            rows.append((startup_s, wall_s, steps, steps * ACTION_HOLD_S / wall_s))
            print(f"repeat {i + 1}/{args.repeats}: start-up {startup_s:.1f} s, {steps} steps = {steps * ACTION_HOLD_S:.1f} s sim in {wall_s:.1f} s wall, "
                  f"x{rows[-1][3]:.2f}", flush=True)
    startup_s, wall_s, _, factor = (float(np.median([r[k] for r in rows])) for k in range(4))
    print(f"\nmedians over {args.repeats} repeats{'':12s}{'measured':>10s}{'reference':>11s}")
    print(f"{'stack start-up (s)':40s}{startup_s:10.1f}")
    print(f"{'episode wall time (s)':40s}{wall_s:10.1f}")
    print(f"{'real-time factor (sim s / wall s)':40s}{factor:10.2f}{'>= ' + str(REF_REALTIME_FACTOR):>11s}   (policy latency {args.delay_ms:.0f} ms injected)")
    print(f"lockstep_speed: realtime_factor={factor:.3f} episode_wall_s={wall_s:.2f} startup_s={startup_s:.2f}")


if __name__ == "__main__":
    main()
