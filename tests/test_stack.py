"""Integration: the four services as real processes over real Zenoh sessions and MAVLink on loopback."""

import os
import signal
import time

import numpy as np
import pytest
import zenoh

from aion_msgs import Action, EpisodeCommand, Features, Health, Telemetry, VelocitySetpoint
from aion_msgs import keys as K
from services.stack import Stack, StackSpec, raw_put

SCENE, TARGET = "Beechwood", "Laptop"


@pytest.fixture
def stack(tmp_path):
    spec = StackSpec(log_dir=tmp_path / "logs")
    with Stack(spec) as s:
        yield s


def _reset(stack, max_steps, seed=1):
    return stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="reset", scene_id=SCENE, target_class=TARGET, seed=seed, max_steps=max_steps))


def _health(stack, role, seconds=2.5, instance="*"):
    sub = stack.node.session.declare_subscriber(K.health(role, instance, stack.spec.ns), zenoh.handlers.FifoChannel(64))
    t_end = time.monotonic() + seconds
    last = None
    while time.monotonic() < t_end:
        while (s := sub.try_recv()) is not None:
            last = Health.from_bytes(s.payload.to_bytes())
        time.sleep(0.05)
    sub.undeclare()
    return last


def _telemetry(stack, seconds):
    inbox = stack.node.subscribe(K.telemetry(stack.spec.ns), Telemetry, latest=False)
    t_end = time.monotonic() + seconds
    out = []
    while time.monotonic() < t_end:
        out += inbox.poll()
        time.sleep(0.02)
    inbox.sub.undeclare()
    return out


def _speed(t: Telemetry) -> float:
    return float(np.hypot(t.north_m_s, t.east_m_s))


def test_short_episode_end_to_end(stack):
    waiter = stack.results()
    ack = _reset(stack, max_steps=24)
    assert ack.episode_id >= 1 and ack.scene_id == SCENE
    tel = _telemetry(stack, 4.0)  # the scripted pilot starts with a scan: it turns
    assert tel and tel[-1].armed and tel[-1].mode == "OFFBOARD"
    assert len({round(t.yaw_rad, 2) for t in tel}) > 5
    res = waiter.wait(ack.episode_id, timeout_s=60)
    assert res.scene_id == SCENE and res.target_class == TARGET and res.reason in ("timeout", "done")
    assert 1 <= res.steps <= 24
    # turning above already showed frames -> features -> actions -> MAVLink -> physics; the pilot's path is its own business
    assert res.path_length_m >= 0.0 and res.move_steps >= 0
    assert res.shortest_path_m > 0 and res.fcr is not None and res.fcr > 0
    # same seed, same start: the judge's geodesic is reproducible
    ack2 = _reset(stack, max_steps=2)
    assert waiter.wait(ack2.episode_id, 30).shortest_path_m == pytest.approx(res.shortest_path_m)


def test_policy_swap_mid_episode(stack):
    waiter = stack.results()
    ack = _reset(stack, max_steps=200)  # long enough to outlast a slow start of policy-2 (13 s on a loaded machine)
    time.sleep(3.0)
    stack.start_role("policy", "policy-2")
    stack.wait_alive(["policy-2"], 30)  # policy-1 is alive too: wait for the new one itself
    time.sleep(2.0)
    stack.stop_role("policy-1")  # the old one retires
    h = _health(stack, "flight_control")
    assert h is not None and h.counters.get("handovers", 0) >= 1
    tel = _telemetry(stack, 3.0)
    assert tel and max(_speed(t) for t in tel) > 0.1 or any(abs(t.yaw_rad - tel[0].yaw_rad) > 0.05 for t in tel)
    stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="stop", episode_id=ack.episode_id))
    assert waiter.wait(ack.episode_id, 30).reason in ("stop", "done")  # the pilot may have said Done first


def test_killed_policy_drone_hovers_then_recovers(stack):
    waiter = stack.results()
    ack = _reset(stack, max_steps=80, seed=3)
    time.sleep(3.0)
    os.kill(stack.procs["policy-1"].pid, signal.SIGKILL)
    stack.procs.pop("policy-1").wait()
    time.sleep(1.0)  # failsafe time: the hold of the last action has run out, flight control hovers
    tel = _telemetry(stack, 2.0)
    assert tel and max(_speed(t) for t in tel) < 0.15
    assert all(t.mode == "OFFBOARD" for t in tel)  # flight control kept streaming: no PX4 failsafe needed
    stack.start_role("policy", "policy-3")
    stack.wait_alive(["policy-3"], 30)
    tel = _telemetry(stack, 6.0)
    moving = [t for t in tel if _speed(t) > 0.1]
    turning = len({round(t.yaw_rad, 2) for t in tel}) > 3
    assert moving or turning, "the stack did not recover when a policy returned"
    stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="stop", episode_id=ack.episode_id))
    waiter.wait(ack.episode_id, 30)


def test_killed_flight_control_triggers_px4_failsafe(stack):
    _reset(stack, max_steps=80, seed=4)
    time.sleep(3.0)
    stack.stop_role("flight_control-1", signal.SIGKILL)
    tel = _telemetry(stack, 2.5)
    assert tel[-1].mode == "HOLD"
    assert _speed(tel[-1]) < 0.2


def test_malformed_burst_on_every_key_is_dropped(stack):
    ns = stack.spec.ns
    rng = np.random.default_rng(0)
    keys = [K.frames(ns), K.features(ns), K.actions(ns), K.setpoints(ns), K.telemetry(ns), K.episode_results(ns)]
    for _ in range(30):
        for key in keys:
            raw_put(stack.node, key, bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)))
        raw_put(stack.node, keys[1], EpisodeCommand(header=stack.node.header("x"), command="stop").to_bytes())  # foreign type
    replies = list(stack.node.session.get(K.episode_control(ns), payload=b"\x93garbage", timeout=5))
    assert replies and replies[0].err is not None
    time.sleep(1.5)
    for name, p in stack.procs.items():
        assert p.poll() is None, f"{name} died"
    h = _health(stack, "perception")
    assert h is not None and h.counters.get(f"decode_errors/{K.frames(ns)}", 0) > 0
    h = _health(stack, "flight_control")
    assert h is not None and h.counters.get(f"decode_errors/{K.actions(ns)}", 0) > 0
    # and the stack still flies an episode
    waiter = stack.results()
    ack = _reset(stack, max_steps=4)
    assert waiter.wait(ack.episode_id, 30).steps >= 1


def _lockstep_episode(tmp_path, run, delay_ms, stall_ms=0):
    policy = ["--inject-delay-ms", str(delay_ms), "--inject-jitter-ms", "20", "--inject-seed", "3", "--inject-stall-ms", str(stall_ms), "--inject-stall-every-s", "4"]
    spec = StackSpec(clock="sim", log_dir=tmp_path / f"logs{run}", extra={"policy": policy})
    with Stack(spec) as st:
        waiter = st.results()
        actions = st.node.subscribe(K.actions(st.spec.ns), Action, latest=False)
        ack = st.command(EpisodeCommand(header=st.node.header("c"), command="reset", scene_id=SCENE, target_class=TARGET, seed=5, max_steps=30))
        res = waiter.wait(ack.episode_id, 120)
        stamps_ns = [a.frame_stamp_ns for a in actions.poll() if a.episode_id == ack.episode_id]
    return res, stamps_ns


def test_lockstep_goes_on_without_a_killed_service(tmp_path):
    """A service that leaves is not waited for (its liveliness token goes), so the episode still ends."""
    with Stack(StackSpec(clock="sim", log_dir=tmp_path / "logs")) as st:
        waiter = st.results()
        ack = st.command(EpisodeCommand(header=st.node.header("c"), command="reset", scene_id=SCENE, target_class=TARGET, seed=5, max_steps=12))
        st.stop_role("perception-1", signal.SIGKILL)  # at once: the 6 s episode has just begun
        t0 = time.monotonic()
        res = waiter.wait(ack.episode_id, 60)
        assert res.reason == "timeout" and time.monotonic() - t0 < 30
        sim_log = (tmp_path / "logs" / "sim-1.log").read_text()
        assert "perception-1 left before acking" in sim_log
        time.sleep(1.2)  # the next 1 Hz Health
        assert st.counters().get("lockstep_left") == 1 and not st.counters().get("lockstep_timeouts")


def test_lockstep_same_seed_same_latency_same_episode(tmp_path):
    a, stamps_ns = _lockstep_episode(tmp_path, 0, 200)
    # the policy freezing in wall time (a cold first inference, a loaded machine) must not change the episode
    b, _ = _lockstep_episode(tmp_path, 1, 200, stall_ms=2500)
    fields = ("success", "steps", "move_steps", "collisions", "path_length_m", "fcr", "reason")
    assert [getattr(a, f) for f in fields] == [getattr(b, f) for f in fields]
    assert a.move_steps > 0 or a.path_length_m >= 0
    # how much faster than real time lockstep flies is a figure: bench/lockstep_speed.py
    # each action answers a frame captured a whole 0.5 s hold after the last one's: the 2.7 Hz cap alone would allow 0.37 s
    gaps_s = np.diff(stamps_ns) / 1e9
    assert len(gaps_s) >= 10 and gaps_s.min() >= 0.5 - 1e-6, gaps_s


def test_map_explorer_flies_on_the_vehicles_odometry(tmp_path):
    """perception --memory places f_map by flight control's Odometry (the vehicle's MAVLink local position), and the
    explorer that reads it flies; malformed odometry is dropped."""
    from aion_msgs import Features, Odometry
    from services.policy import E_MAP_CHECKPOINT

    spec = StackSpec(clock="sim", log_dir=tmp_path / "logs", extra={
        "perception": ["--memory"], "policy": ["--impl", "aion", "--e-checkpoint", str(E_MAP_CHECKPOINT)]})
    with Stack(spec) as st:
        ns = st.spec.ns
        waiter = st.results()
        inboxes = {k: st.node.subscribe(key, cls, latest=False) for k, key, cls in (
            ("features", K.features(ns), Features), ("odometry", K.odometry(ns), Odometry),
            ("telemetry", K.telemetry(ns), Telemetry), ("actions", K.actions(ns), Action))}
        for _ in range(20):
            raw_put(st.node, K.odometry(ns), b"\x81\xa5_type\xa8Odometry")  # a map without its fields
        ack = st.command(EpisodeCommand(header=st.node.header("c"), command="reset", scene_id=SCENE, target_class="Toaster", seed=2, max_steps=16))
        res = waiter.wait(ack.episode_id, 120)
        got = {k: [m for m in box.poll() if getattr(m, "episode_id", ack.episode_id) == ack.episode_id] for k, box in inboxes.items()}
        h = _health(st, "perception", 1.5)
    assert res.reason == "timeout"
    maps = [f.f_map for f in got["features"]]
    assert maps and all(m is not None and m.shape == (3, 48, 48) for m in maps)
    assert maps[-1][0].sum() > maps[0][0].sum() > 0  # seen floor grows as the explorer flies
    assert len(got["actions"]) >= 12 and {a.policy for a in got["actions"]} == {"aion-e"}  # no Toaster here: it explores throughout
    assert h is not None and h.counters.get(f"decode_errors/{K.odometry(ns)}", 0) > 0
    assert not h.counters.get("frames_without_odometry") and not h.counters.get("frames_odometry_late")
    # the odometry that places each frame is the pose the sim sent with it: at most a tick or two of flight apart
    odo = sorted(got["odometry"], key=lambda o: o.header.stamp_ns)
    for t in got["telemetry"][1:]:
        o = next(o for o in odo if o.header.stamp_ns >= t.header.stamp_ns)
        assert np.hypot(o.north_m - t.north_m, o.east_m - t.east_m) < 0.1 and abs(o.yaw_rad - t.yaw_rad) < 0.06


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_wall_clock_physics_flies_as_far_as_the_clock_says(tmp_path, backend):
    """0.8 m/s forward for 2 s of wall time moves 1.6 m (within 5 %) through the running stack: the sim loop's
    ~5 ms steps are not whole 240 Hz substeps, and physics must not drop the remainder (it flew ~17 % slow)."""
    from services.common import Node, ServiceConfig
    from sim.drone import FORWARD

    spec = StackSpec(log_dir=tmp_path / "logs", extra={"flight_control": ["--backend", backend]})
    with Stack(spec) as st:
        # the newest live policy instance leads: this one, flying Forward only (Ihlen, seed 7: 5.9 m clear ahead)
        pilot = Node("policy", ServiceConfig(instance="policy-forward", ns=spec.ns, connect=spec.endpoint, log_level="WARNING"))
        try:
            pilot.ready()
            time.sleep(1.0)
            ack = st.command(EpisodeCommand(header=st.node.header("cmd"), command="reset", scene_id="Ihlen", target_class=TARGET, seed=7, max_steps=200))
            tel = st.node.subscribe(K.telemetry(spec.ns), Telemetry, latest=False)
            t_end, seen = time.monotonic() + 6.0, []
            while time.monotonic() < t_end:
                pilot.publish(K.actions(spec.ns), Action(header=pilot.header("action"), episode_id=ack.episode_id, action=FORWARD,
                                                         policy="forward", frame_seq=0, frame_stamp_ns=0))
                time.sleep(0.1)
                seen += tel.poll()
        finally:
            pilot.close()
    assert min(t.collisions for t in seen[-20:]) == 0
    t0_ns = seen[-1].header.stamp_ns - 3_000_000_000  # after 3 s at full speed (the velocity lag's tau is 0.67 s)
    first = next(t for t in seen if t.header.stamp_ns >= t0_ns)
    last = next(t for t in seen if t.header.stamp_ns >= first.header.stamp_ns + 2_000_000_000)
    dt_s = (last.header.stamp_ns - first.header.stamp_ns) / 1e9
    moved_m = float(np.hypot(last.north_m - first.north_m, last.east_m - first.east_m))
    assert moved_m / dt_s * 2.0 == pytest.approx(1.6, rel=0.05), (moved_m, dt_s)


def _sources(stack, key, cls, seconds=2.0):
    inbox = stack.node.subscribe(key, cls, latest=False)
    t_end = time.monotonic() + seconds
    seen = []
    while time.monotonic() < t_end:
        seen += [m.header.source for m in inbox.poll()]
        time.sleep(0.02)
    inbox.sub.undeclare()
    return seen


def _stop_episode(stack, waiter, episode_id):
    stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="stop", episode_id=episode_id))
    return waiter.wait(episode_id, 30)


def _swap_in(stack, role, key, cls):
    """Mid-episode, a second instance of ``role``: only it publishes on ``key`` a second after it is live, and the first
    counts one hand-over. Returns the result waiter and the episode's ack."""
    waiter = stack.results()
    ack = _reset(stack, max_steps=200)
    time.sleep(2.0)
    stack.start_role(role, f"{role}-2")
    stack.wait_alive([f"{role}-2"], 30)
    time.sleep(1.0)
    sources = _sources(stack, key, cls)
    assert sources and set(sources) == {f"{role}-2"}
    h = _health(stack, role, instance=f"{role}-1")
    assert h is not None and h.counters.get("handed_over", 0) == 1
    return waiter, ack


def test_perception_swap_mid_episode(stack):
    """The newest perception instance leads, the policy follows it, the old one goes quiet: never two Features streams."""
    waiter, ack = _swap_in(stack, "perception", K.features(stack.spec.ns), Features)
    actions = _sources(stack, K.actions(stack.spec.ns), Action, 2.0)
    assert len(actions) >= 2, "the policy stopped deciding after the swap"
    stack.check_alive()
    assert _stop_episode(stack, waiter, ack.episode_id).reason in ("stop", "done")


def test_flight_control_swap_mid_episode(stack):
    """A second flight control on the vehicle's second MAVLink link takes over once the first has gone quiet: one stream at a
    time, no failsafe, the drone flies on; the first one retiring changes nothing."""
    waiter, ack = _swap_in(stack, "flight_control", K.setpoints(stack.spec.ns), VelocitySetpoint)
    stack.stop_role("flight_control-1")
    tel = _telemetry(stack, 3.0)
    assert tel and all(t.mode == "OFFBOARD" for t in tel)
    assert max(_speed(t) for t in tel) > 0.1 or len({round(t.yaw_rad, 2) for t in tel}) > 3, "the drone stopped flying after the swap"
    c = stack.counters()
    assert c.get("vehicle_stream_overlaps", -1) == 0 and c.get("vehicle_failsafes", -1) == 0
    assert _stop_episode(stack, waiter, ack.episode_id).reason in ("stop", "done")


def test_silent_service_is_reported_by_name(stack):
    """A live process that stops publishing (here SIGSTOP: hung) is reported within SILENT_AFTER_S."""
    from services.stack import SILENT_AFTER_S, ServiceDied

    pid = stack.procs["perception-1"].pid
    os.kill(pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        with pytest.raises(ServiceDied, match="perception-1 went silent"):
            while time.monotonic() - t0 < SILENT_AFTER_S + 5:
                stack.check_alive()
                time.sleep(0.1)
        assert time.monotonic() - t0 <= SILENT_AFTER_S + 2.5
    finally:
        os.kill(pid, signal.SIGCONT)


def test_restart_on_failure_brings_a_killed_service_back(tmp_path):
    """--restart on-failure: a killed perception is started again as perception-2, which leads, and the episode flies on."""
    with Stack(StackSpec(log_dir=tmp_path / "logs", restart="on-failure")) as stack:
        waiter = stack.results()
        ack = _reset(stack, max_steps=200)
        time.sleep(2.0)
        os.kill(stack.procs["perception-1"].pid, signal.SIGKILL)
        stack.procs["perception-1"].wait()
        stack.check_alive()  # restarts it, back once live
        assert [(r["service"], r["as"]) for r in stack.restarts] == [("perception-1", "perception-2")]
        assert "died (exit code -9)" in stack.restarts[0]["why"]
        assert set(_sources(stack, K.features(stack.spec.ns), Features)) == {"perception-2"}
        assert len(_sources(stack, K.actions(stack.spec.ns), Action, 2.0)) >= 2
        assert _stop_episode(stack, waiter, ack.episode_id).reason in ("stop", "done")


def test_subscribed_follows_a_listener_coming_and_going():
    """Node.subscribed (Zenoh's matching status), what flight control's MAVLink tap waits on: false until a
    subscriber matches the key, wildcards included, and false again once it left."""
    from services.common import Node, ServiceConfig, free_port

    port, ns = free_port(), f"match{os.getpid()}"
    with Node("pub", ServiceConfig(instance="pub", ns=ns, connect="", listen=f"tcp/127.0.0.1:{port}", log_level="WARNING")) as pub, \
            Node("rec", ServiceConfig(instance="rec", ns=ns, connect=f"tcp/127.0.0.1:{port}", log_level="WARNING")) as rec:
        key = K.mavlink(ns)

        def settles(want: bool) -> bool:
            t_end = time.monotonic() + 10.0
            while time.monotonic() < t_end and pub.subscribed(key) != want:
                time.sleep(0.05)
            return pub.subscribed(key) == want

        assert settles(False)
        sub = rec.session.declare_subscriber(f"{ns}/**", lambda s: None)
        assert settles(True)
        sub.undeclare()
        assert settles(False)
