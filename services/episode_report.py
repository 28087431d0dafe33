"""One PNG per episode of a recording: what the camera saw when the target was first detected, its depth with the
box, the flight from above (start, first detection, hand-over, contacts, end) and the latency of every decision.

    python -m services.episode_report runs/stack/logs/recording-2026-12-22T12-00-00Z.mcap [--out DIR]

``run_stack --record`` writes them beside the recording and prints where.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from agents.figures import draw_plan  # noqa: E402
from agents.files import save_figure  # noqa: E402
from aion_msgs import Action, EpisodeResult, Features, RgbdFrame, Telemetry, VelocitySetpoint  # noqa: E402
from sim.envs import load_scene  # noqa: E402

from .recording import RecordingError, messages, metadata  # noqa: E402


@dataclass
class Episode:
    """What one episode left in a recording, in stack time (ns)."""

    episode_id: int
    start_ns: int
    result: EpisodeResult | None = None
    first_detection: Features | None = None
    last_frame_seq: int = -1
    actions: list[Action] = field(default_factory=list)
    feature_ms: list[tuple[int, float]] = field(default_factory=list)
    """(frame stamp, capture -> features ms)."""


def collect(path: Path) -> tuple[list[Episode], list[Telemetry], dict[int, int]]:
    """The episodes (by their first frame), all telemetry, and per frame seq (the simulator's, unique in a run) the
    stamp of the first setpoint that carried that frame's action: one pass over the small channels."""
    episodes: dict[int, Episode] = {}
    telemetry: list[Telemetry] = []
    setpoint_ns: dict[int, int] = {}
    for r in messages(path, {"/sim/frame", "/perception/features", "/policy/action", "/flight/setpoint", "/sim/telemetry", "/sim/result"}):
        m = r.msg
        if isinstance(m, RgbdFrame):
            episodes.setdefault(m.episode_id, Episode(m.episode_id, m.header.stamp_ns)).last_frame_seq = m.header.seq
        elif isinstance(m, Telemetry):
            telemetry.append(m)
        elif isinstance(m, Features) and (ep := episodes.get(m.episode_id)) is not None:
            ep.feature_ms.append((m.frame_stamp_ns, (m.header.stamp_ns - m.frame_stamp_ns) / 1e6))
            if m.target_detected and ep.first_detection is None:
                ep.first_detection = m
        elif isinstance(m, Action) and (ep := episodes.get(m.episode_id)) is not None:
            ep.actions.append(m)
        elif isinstance(m, VelocitySetpoint):
            setpoint_ns.setdefault(m.frame_seq, m.header.stamp_ns)
        elif isinstance(m, EpisodeResult) and (ep := episodes.get(m.episode_id)) is not None:
            ep.result = m
    return [e for e in episodes.values() if e.result is not None], telemetry, setpoint_ns


def shown_frame(ep: Episode) -> int:
    """The frame a report shows: the first detection's, else the episode's last."""
    return ep.first_detection.frame_seq if ep.first_detection is not None else ep.last_frame_seq


def frames_of(path: Path, wanted: set[tuple[int, int]]) -> dict[tuple[int, int], RgbdFrame]:
    """The frames named by (episode id, seq), in one pass over the camera channel that ends once all are found
    (a report per episode, not a pass per episode: a lockstep recording holds hundreds of MB of frames)."""
    found: dict[tuple[int, int], RgbdFrame] = {}
    if not wanted:
        return found
    for r in messages(path, {"/sim/frame"}):
        m = r.msg
        if isinstance(m, RgbdFrame) and (key := (m.episode_id, m.header.seq)) in wanted:
            found[key] = m
            if len(found) == len(wanted):
                break
    return found


def _box(ax, f: Features, w: int, h: int) -> None:  # noqa: ANN001
    cx, cy, bw, bh = (float(v) for v in f.f_bbox[:4])
    ax.add_patch(plt.Rectangle(((cx - bw / 2) * w - 0.5, (cy - bh / 2) * h - 0.5), bw * w, bh * h, fill=False, color="lime", lw=1.5))


def report(path: Path, ep: Episode, frame: RgbdFrame | None, telemetry: list[Telemetry], setpoint_ns: dict[int, int], out: Path,
           clock: str = "wall") -> Path:
    assert ep.result is not None
    res = ep.result
    end_ns = res.header.stamp_ns
    track = [t for t in telemetry if ep.start_ns <= t.header.stamp_ns <= end_ns]
    xy = np.array([(t.north_m, -t.east_m) for t in track]) if track else np.zeros((0, 2))  # NED -> world x north, y west
    fig, axes = plt.subplots(1, 4, figsize=(17, 4.2), gridspec_kw={"width_ratios": [1, 1, 1.3, 1.3]})
    det = ep.first_detection
    if frame is not None:
        h, w = frame.rgb.shape[:2]
        axes[0].imshow(frame.rgb)
        d = axes[1].imshow(np.where(np.isfinite(frame.depth_m), frame.depth_m, np.nan), cmap="magma_r", vmin=0, vmax=5)
        fig.colorbar(d, ax=axes[1], shrink=0.7, label="depth (m)")
        if det is not None:
            _box(axes[0], det, w, h)
            _box(axes[1], det, w, h)
            axes[0].set_title(f"first detection of {res.target_class} (frame {det.frame_seq})", fontsize=8)
            axes[1].set_title(f"depth, target at {det.target_range_m:.2f} m", fontsize=8)
        else:
            axes[0].set_title(f"last frame: {res.target_class} never detected", fontsize=8)
            axes[1].set_title("depth", fontsize=8)
    for ax in axes[:2]:
        ax.set_xticks([])
        ax.set_yticks([])
    ax = axes[2]
    draw_plan(ax, load_scene(res.scene_id), res.target_class)
    if len(xy):
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=1.2)
        ax.plot(*xy[0], "o", color="lime", mec="k", ms=7, label="start")
        ax.plot(*xy[-1], "X", color="orange", mec="k", ms=8, label=f"end ({res.reason})")

        def at(t_ns: int) -> np.ndarray:
            i = int(np.argmin([abs(t.header.stamp_ns - t_ns) for t in track]))
            return xy[i]

        if det is not None:
            ax.plot(*at(det.frame_stamp_ns), "*", color="gold", mec="k", ms=13, label="first detection")
        seats = [a.policy for a in ep.actions]
        if handed := next((a for a in ep.actions if a.policy != seats[0]), None) if seats else None:
            ax.plot(*at(handed.frame_stamp_ns), "D", color="magenta", mec="k", ms=7, label=f"hand-over to {handed.policy}")
        hits = [i for i in range(1, len(track)) if track[i].collisions > track[i - 1].collisions]
        if hits:
            ax.plot(xy[hits, 0], xy[hits, 1], "x", color="red", ms=9, mew=2, label=f"contact ({len(hits)})")
        ax.legend(fontsize=6, loc="best")
    ax.set_title(f"{res.scene_id}: {'success' if res.success else 'failure'}, {res.steps} actions, "
                 f"{res.path_length_m:.1f} m, {res.collisions} collisions", fontsize=8)
    ax.tick_params(labelsize=6)
    ax = axes[3]
    t0 = ep.start_ns
    if ep.feature_ms:
        ts, ms = zip(*ep.feature_ms, strict=True)
        ax.plot([(t - t0) / 1e9 for t in ts], ms, ".", ms=3, color="0.5", label="capture -> features")
    acts = [((a.frame_stamp_ns - t0) / 1e9, (a.header.stamp_ns - a.frame_stamp_ns) / 1e6) for a in ep.actions]
    if acts:
        ax.plot(*zip(*acts, strict=True), "o", ms=3, color="tab:blue", label="capture -> action")
    sps = [((a.frame_stamp_ns - t0) / 1e9, (setpoint_ns[a.frame_seq] - a.frame_stamp_ns) / 1e6) for a in ep.actions if a.frame_seq in setpoint_ns]
    if sps:
        ax.plot(*zip(*sps, strict=True), "^", ms=3, color="tab:red", label="capture -> setpoint (e2e)")
    ax.set_xlabel("time in episode (s, stack clock)", fontsize=7)
    ax.set_ylabel("latency (ms)", fontsize=7)
    ax.set_title("latency of every decision" + (" (lockstep: the sim clock's modelled delays)" if clock == "sim" else ""), fontsize=8)
    ax.legend(fontsize=6)
    ax.tick_params(labelsize=6)
    fig.suptitle(f"episode {ep.episode_id}: find {res.target_class} (seed {res.seed})", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out / f"episode-{ep.episode_id}.png", dpi=80, drawn_from={"recording": str(path)})


def write_reports(path: Path, out: Path | None = None, only: set[int] | None = None) -> list[Path]:
    """A PNG per finished episode (``only``: those ids), into ``out`` (default: beside the recording, in <stem>-episodes/)."""
    out = out or path.with_name(f"{path.stem}-episodes")
    clock = metadata(path).get("clock", "wall")
    episodes, telemetry, setpoint_ns = collect(path)
    episodes = [ep for ep in episodes if only is None or ep.episode_id in only]
    frames = frames_of(path, {(ep.episode_id, shown_frame(ep)) for ep in episodes})
    return [report(path, ep, frames.get((ep.episode_id, shown_frame(ep))), telemetry, setpoint_ns, out, clock) for ep in episodes]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.episode_report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", type=Path, help="an MCAP recording (services.recorder)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the PNGs (default: <recording stem>-episodes/ beside it)")
    ap.add_argument("--episodes", default="", help="comma-separated episode ids (default: every finished episode)")
    args = ap.parse_args(argv)
    if not args.file.is_file():
        ap.error(f"file {str(args.file)!r}: no such file")
    try:
        only = {int(e) for e in args.episodes.split(",") if e} or None
    except ValueError:
        ap.error(f"--episodes {args.episodes!r} must be comma-separated integers")
    try:
        paths = write_reports(args.file, args.out, only)
    except RecordingError as e:
        ap.error(str(e))
    print("\n".join(f"wrote {p}" for p in paths) or "no finished episode in the recording")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
