"""Hosts as data: topology files, hosts as network namespaces with a router each, and the stack flown across them.

The namespace tests need root and iproute2 (CI runs as root); elsewhere they are skipped with the reason."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.topology import Hosts, TopologyError, can_make_hosts, load

ROOT = Path(__file__).resolve().parent.parent
THREE = ROOT / "topologies" / "three-hosts.toml"
needs_netns = pytest.mark.skipif(bool(can_make_hosts()), reason=can_make_hosts() or "")


def _netns() -> list[str]:
    return subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()


def test_committed_topologies_load():
    t = load(THREE)
    assert [h.name for h in t.hosts] == ["simhost", "compute", "companion"]
    assert t.host_of("flight_control").address == "10.213.0.3" and t.bridge_address == "10.213.0.254"
    for path in (ROOT / "topologies").glob("*.toml"):
        assert load(path).hosts


@pytest.mark.parametrize("text, field", [
    ('[hosts.a]\nservices = ["sim", "perception", "policy"]', "flight_control"),  # a service runs nowhere
    ('[hosts.a]\nservices = ["sim", "sim", "perception", "policy", "flight_control"]', "hosts.a.services"),
    ('[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control", "radar"]', "'radar' unknown"),
    ('[hosts.A]\nservices = ["sim", "perception", "policy", "flight_control"]', "hosts.A"),
    ('subnet = "8.8.8.0/24"\n[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]', "subnet"),
    ('[link]\ndelay_ms = 50\n[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]', "per host"),
    ('[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]\nlink = {loss = 0.1}', "hosts.a.link.loss"),
    ('[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]\nlink = {loss_pct = 60}', "hosts.a.link.loss_pct=60 must be a number in [0, 50]"),
    ('[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]\nlink = {delay_ms = -5}', "hosts.a.link.delay_ms=-5"),
    ('[hosts.a\nservices = []', "not TOML"),
    ('[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]\naddress = "192.168.1.5"', "hosts.a.address='192.168.1.5'"),
    ('[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]\nadress = "10.213.0.5"', "hosts.a.adress: unknown"),
    ('tcp_congestion = "BBR; rm"\n[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]', "tcp_congestion='BBR; rm'"),
])
def test_bad_topologies_name_the_field(tmp_path, text, field):
    path = tmp_path / "t.toml"
    path.write_text(text)
    with pytest.raises(TopologyError, match=field.replace("[", r"\[")):
        load(path)


def test_run_stack_refuses_a_bad_topology_in_one_line(tmp_path):
    (tmp_path / "t.toml").write_text('[hosts.a]\nservices = ["sim"]')
    out = subprocess.run([sys.executable, "-m", "services.run_stack", "--topology", str(tmp_path / "t.toml")], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 2 and "no host runs 'perception'" in out.stderr.strip().splitlines()[-1]


@needs_netns
def test_hosts_are_namespaces_with_no_route_beyond_the_bridge():
    t = load(THREE)
    with Hosts(t, tag=f"t{os.getpid() % 10000}") as hosts:
        names = [hosts.netns(h) for h in t.hosts]
        assert set(names) <= set(_netns())
        for h in t.hosts:
            routes = subprocess.run([*hosts.exec_prefix(h), "ip", "route"], capture_output=True, text=True).stdout.strip().splitlines()
            assert routes and all(r.startswith("10.213.0.0/24") for r in routes), routes  # no default route: nowhere else to go
        probe = "import socket,sys; s=socket.socket(); s.settimeout(1); sys.exit(0 if s.connect_ex(('10.213.0.1', 9)) in (111,) else 1)"
        assert subprocess.run([*hosts.exec_prefix(t.hosts[2]), sys.executable, "-c", probe]).returncode == 0  # simhost answers (refused)
    assert not set(names) & set(_netns())


@needs_netns
def test_a_subnet_an_interface_here_holds_is_refused_naming_it(tmp_path):
    # what another program holds fails at once, naming its interface; only this module's own leftovers are waited for
    (tmp_path / "t.toml").write_text('subnet = "10.214.0.0/24"\n[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]\n')
    subprocess.run(["ip", "link", "add", "xtaken0", "type", "bridge"], check=True)
    try:
        subprocess.run(["ip", "addr", "add", "10.214.0.9/24", "dev", "xtaken0"], check=True)
        t0 = time.monotonic()
        with pytest.raises(TopologyError, match="subnet=10.214.0.0/24: interface xtaken0 here already has an address"):
            Hosts(load(tmp_path / "t.toml"), tag="tsub").up()
        assert time.monotonic() - t0 < 2.0
    finally:
        subprocess.run(["ip", "link", "del", "xtaken0"], capture_output=True)
    assert "tsub" not in " ".join(_netns())


@needs_netns
def test_hosts_take_the_congestion_control_asked_or_refuse_it_by_name(tmp_path):
    one = '[hosts.a]\nservices = ["sim", "perception", "policy", "flight_control"]\n'
    (tmp_path / "bad.toml").write_text('tcp_congestion = "nosuchcc"\n' + one)
    with pytest.raises(TopologyError, match=r"tcp_congestion='nosuchcc': a network namespace here may use \["):
        Hosts(load(tmp_path / "bad.toml"), tag="tcc").up()
    assert "tcc" not in " ".join(_netns())
    (tmp_path / "reno.toml").write_text('subnet = "10.215.0.0/24"\ntcp_congestion = "reno"\n' + one)
    with Hosts(load(tmp_path / "reno.toml"), tag="tcc") as hosts:
        got = subprocess.run([*hosts.exec_prefix(hosts.topology.hosts[0]), "cat", "/proc/sys/net/ipv4/tcp_congestion_control"],
                             capture_output=True, text=True, check=True).stdout.strip()
    assert got == "reno"


@needs_netns
def test_stack_flies_across_three_hosts_and_cleans_up(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.run_stack", "--topology", str(THREE), "--episodes", "1", "--max-steps", "6",
                          "--out", str(tmp_path), "--impl", "scripted"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["ending"] == "done"
    assert "router-3" in out.stdout and "simhost 10.213.0.1" in out.stdout
    latency = json.loads((tmp_path / "latency.json").read_text())
    assert latency["frame_to_setpoint"]["n"] == 6  # every action crossed compute -> companion, every setpoint companion -> simhost
    assert not [n for n in _netns() if n.startswith("aion")]


@needs_netns
def test_ctrl_c_takes_the_hosts_down(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "services.run_stack", "--topology", str(THREE), "--episodes", "3", "--max-steps", "60",
                             "--out", str(tmp_path), "--impl", "scripted"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        assert proc.stdout is not None
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and "stack up" not in (proc.stdout.readline() or "stack up"):
            pass
        assert [n for n in _netns() if n.startswith(f"aion{proc.pid}-")], "no namespaces while the stack is up"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not [n for n in _netns() if n.startswith(f"aion{proc.pid}-")]


def decisions(stack, mon, seconds: float) -> int:
    """Actions the monitor hears in ``seconds`` while the stack is watched (a dead or silent service raises or restarts)."""
    before, t_end = mon.actions, time.monotonic() + seconds
    while time.monotonic() < t_end:
        mon.poll()
        stack.check_alive()
        time.sleep(0.05)
    return mon.actions - before


def _client(endpoint: str, tls: dict | None, auth: dict | None = None):
    """A Zenoh client session from the root namespace; raises when the router refuses it."""
    import zenoh

    from services.zenoh_config import session_config

    return zenoh.open(session_config("client", endpoint, tls=tls, auth=auth))


def _sniff(interface: str, seconds: float) -> list[bytes]:
    """Every frame on ``interface`` for ``seconds`` (AF_PACKET, root): what an eavesdropper on the link sees."""
    import socket

    s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(0x0003))
    s.bind((interface, 0))
    s.settimeout(0.2)
    frames, t_end = [], time.monotonic() + seconds
    while time.monotonic() < t_end:
        try:
            frames.append(s.recv(65535))
        except TimeoutError:
            pass
    s.close()
    return frames


@needs_netns
def test_links_are_mutual_tls_and_only_the_policy_may_send_actions(tmp_path):
    """No certificate, another CA's, no or a wrong password, or a valid identity of the wrong role: nothing gets through; and an eavesdropper on
    the bridge sees no plaintext (the episode's target name never appears in a captured frame)."""
    from aion_msgs import Action, EpisodeCommand
    from aion_msgs import keys as K
    from services.certs import make_pki
    from services.stack import Stack, StackSpec
    from services.zenoh_config import auth_settings, tls_settings

    t = load(THREE)
    spec = StackSpec(topology=t, log_dir=tmp_path / "logs", extra={"policy": ["--impl", "scripted"]})
    with Stack(spec) as stack:
        assert spec.pki is not None and stack.node is not None
        router = t.router_endpoint(t.hosts[1])  # compute's, where the policy publishes
        with pytest.raises(Exception, match="Unable to connect"):
            _client(router, None)  # plain TCP/TLS without a certificate
        other = make_pki(tmp_path / "other-ca", {"policy": ["10.213.0.2"]})
        with pytest.raises(Exception, match="Unable to connect"):
            _client(router, tls_settings(str(other), "policy"))  # a certificate from another CA
        with pytest.raises(Exception, match="Unable to connect"):
            _client(router, tls_settings(str(spec.pki), "policy"))  # the right certificate, no password
        with pytest.raises(Exception, match="Unable to connect"):
            _client(router, tls_settings(str(spec.pki), "policy"), {"user": "policy", "password": "guess"})
        t_end = time.monotonic() + 3.0  # the router counts each refusal in its next Health (1 Hz)
        while time.monotonic() < t_end and sum(v for k, v in stack.counters("router-2").items() if k.startswith("zenoh_refused/")) < 3:
            time.sleep(0.2)
        refused = stack.counters("router-2")
        assert refused.get("zenoh_refused/no_password") == 1 and refused.get("zenoh_refused/bad_password") == 1, refused
        assert refused.get("zenoh_refused/tls", 0) >= 1, refused
        assert "refused a session (bad_password)" in (spec.log_dir / "router-2.log").read_text()
        got: list[str] = []
        sub = stack.node.session.declare_subscriber(K.actions(spec.ns), lambda s: got.append(Action.from_bytes(s.payload.to_bytes()).policy))
        time.sleep(0.5)
        for identity in ("perception", "policy"):  # a valid certificate of the wrong role, then the right one
            c = _client(router, tls_settings(str(spec.pki), identity), auth_settings(str(spec.pki), identity, router=False))
            time.sleep(0.5)
            c.put(K.actions(spec.ns), Action(stack.node.header("rogue"), 999, 2, f"test-{identity}", 0, 0).to_bytes())
            time.sleep(0.5)
            c.close()
        sub.undeclare()
        assert "test-policy" in got and "test-perception" not in got
        assert spec.hosts is not None
        link = spec.hosts.link(t.hosts[0])  # simhost's veth: its frames, telemetry and results leave there
        stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="reset", scene_id="Beechwood", target_class="Laptop",
                                     seed=1, max_steps=8))
        frames = _sniff(link, 3.0)
    assert len(frames) > 100 and sum(len(f) for f in frames) > 100_000  # camera frames crossed simhost -> compute, encrypted
    assert not [f for f in frames if b"Laptop" in f], "a plaintext payload crossed the bridge"


@needs_netns
def test_a_killed_router_is_restarted_and_its_clients_reconnect(tmp_path):
    """compute's router killed mid-episode: the decisions stop (the drone hovers on stale actions), the stack starts
    it again (--restart on-failure), perception and the policy reconnect by themselves and the episode flies on."""
    from aion_msgs import EpisodeCommand
    from services.monitor import LatencyMonitor
    from services.stack import Stack, StackSpec

    spec = StackSpec(topology=load(THREE), log_dir=tmp_path / "logs", restart="on-failure", extra={"policy": ["--impl", "scripted"]})
    with Stack(spec) as stack:
        assert stack.node is not None
        mon = LatencyMonitor(stack.node)
        ack = stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="reset", scene_id="Beechwood", target_class="Laptop",
                                           seed=1, max_steps=60))
        waiter = stack.results()

        def fly(seconds: float) -> int:
            return decisions(stack, mon, seconds)

        assert fly(3.0) >= 4
        stack.procs["router-2"].send_signal(signal.SIGKILL)
        stack.procs["router-2"].wait(10)
        assert fly(1.0) <= 1  # check_alive restarts it within this second
        assert [r["as"] for r in stack.restarts] == ["router-2"]
        assert fly(5.0) >= 5, "no decisions after the router came back"
        assert stack.counters("perception").get("zenoh_reconnects", 0) >= 1 and stack.counters("policy").get("zenoh_reconnects", 0) >= 1
        res = waiter.wait(ack.episode_id, 120, on_tick=mon.poll)
        assert res.steps > 10 and res.reason == "timeout"


@needs_netns
def test_a_ten_percent_loss_on_a_link_for_a_whole_episode_is_counted_and_survived(tmp_path):
    """10 % loss each way on compute's link (services.wire in place of its veth) for a whole episode: nothing dies,
    the episode ends, the wire drops about a tenth of each way's frames and simhost's TCP sends its lost frames again."""
    lossy = tmp_path / "lossy.toml"
    lossy.write_text(THREE.read_text().replace('services = ["perception", "policy"]', 'services = ["perception", "policy"]\nlink = {loss_pct = 10}'))
    out = subprocess.run([sys.executable, "-m", "services.run_stack", "--topology", str(lossy), "--episodes", "1", "--max-steps", "12",
                          "--out", str(tmp_path), "--impl", "scripted"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ending"] == "done" and summary["episodes"] == 1
    compute = summary["links"]["compute"]
    for way in ("out", "in"):
        assert compute[way]["frames"] > 500 and 0.06 <= compute[way]["dropped"] / compute[way]["frames"] <= 0.14, compute
    assert summary["links"]["simhost"]["tcp_retrans_segs"] > 0  # what compute lost of simhost's frames, sent again
    assert "link compute (loss 10 %)" in out.stdout and "wire-2" in out.stdout
    e2e = json.loads((tmp_path / "latency.json").read_text())["frame_to_setpoint"]
    assert e2e["n"] >= 1 and e2e["p50"] > 0  # reported; how many of the 12 decisions got through in time varies with the losses


@needs_netns
def test_a_link_down_for_two_seconds_pauses_the_decisions_and_the_flight_resumes(tmp_path):
    """compute's link down for 2 s (ip link set down on its veth): no frame reaches perception, so no decision; the
    drone hovers on the stale action; with the link back the same sessions carry on (TCP retransmits) and nothing dies."""
    from aion_msgs import EpisodeCommand
    from services.monitor import LatencyMonitor
    from services.stack import Stack, StackSpec

    t = load(THREE)
    spec = StackSpec(topology=t, log_dir=tmp_path / "logs", extra={"policy": ["--impl", "scripted"]})
    with Stack(spec) as stack:
        assert stack.node is not None and spec.hosts is not None
        mon = LatencyMonitor(stack.node)
        stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="reset", scene_id="Beechwood", target_class="Laptop",
                                     seed=1, max_steps=80))

        def fly(seconds: float) -> int:
            return decisions(stack, mon, seconds)

        assert fly(3.0) >= 4
        link = spec.hosts.link(t.hosts[1])
        subprocess.run(["ip", "link", "set", link, "down"], check=True)
        try:
            assert fly(2.0) <= 2  # at most what was already on its way
        finally:
            subprocess.run(["ip", "link", "set", link, "up"], check=True)
        assert fly(8.0) >= 5, "the decisions did not resume once the link was back"
        assert all(p.poll() is None for p in stack.procs.values())


@needs_netns
def test_the_companion_cut_from_the_vehicle_sends_it_to_hold(tmp_path):
    """companion's link down: the vehicle on simhost hears no setpoint for COM_OF_LOSS_T (1 s) and leaves OFFBOARD
    for HOLD, as PX4 does (services/vehicle.py); its telemetry still reaches the driver over simhost's own link."""
    from aion_msgs import EpisodeCommand, Telemetry
    from aion_msgs import keys as K
    from services.stack import Stack, StackSpec

    t = load(THREE)
    spec = StackSpec(topology=t, log_dir=tmp_path / "logs", extra={"policy": ["--impl", "scripted"]})
    with Stack(spec) as stack:
        assert stack.node is not None and spec.hosts is not None
        stack.command(EpisodeCommand(header=stack.node.header("cmd"), command="reset", scene_id="Beechwood", target_class="Laptop",
                                     seed=4, max_steps=80))
        telemetry = stack.node.subscribe(K.telemetry(spec.ns), Telemetry, latest=False)
        time.sleep(2.0)
        assert telemetry.poll()[-1].mode == "OFFBOARD"
        link = spec.hosts.link(t.hosts[2])
        subprocess.run(["ip", "link", "set", link, "down"], check=True)
        try:
            time.sleep(2.5)
            last = telemetry.poll()[-1]
        finally:
            subprocess.run(["ip", "link", "set", link, "up"], check=True)
        assert last.mode == "HOLD" and (last.north_m_s ** 2 + last.east_m_s ** 2) ** 0.5 < 0.2


@needs_netns
def test_a_swept_link_delay_shows_in_the_hops_that_cross_it(tmp_path):
    """sweep --link-delay-ms 0,50: each point flies the topology with that one-way delay on the policy host's link
    (services.wire), on the wall clock, the hosts on TCP Reno. The action crosses it once on its way to flight
    control, and the camera frame (114 KB) once on its way to perception: each hop gains 50 ms (within 10 %); the end
    to end crosses the link twice."""
    bad = subprocess.run([sys.executable, "-m", "services.sweep", "--link-delay-ms", "0,50"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "give --topology" in bad.stderr
    reno = tmp_path / "three-hosts-reno.toml"  # a congestion control that does not pace: BBR adds ~10 ms to a 114 KB frame
    reno.write_text('tcp_congestion = "reno"\n' + THREE.read_text())
    out = subprocess.run([sys.executable, "-m", "services.sweep", "--topology", str(reno), "--link-delay-ms", "0,50", "--episodes", "1",
                          "--max-steps", "12", "--impl", "scripted", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    data = json.loads((tmp_path / "sweep.json").read_text())
    pts = data["points"]
    assert [(p["link_host"], p["link_delay_ms"]) for p in pts] == [("compute", 0.0), ("compute", 50.0)]
    assert "sim_e2e_p50_ms" not in pts[0] and pts[1]["wall_e2e_p50_ms"] - pts[0]["wall_e2e_p50_ms"] >= 90.0, pts
    assert "episodes a point" in data["sr_resolution"] and "link ms" in out.stdout
    p50 = {}
    for name, tag in (("plain", "link0ms_loss0_hz2.7"), ("delayed", "link50ms_loss0_hz2.7")):
        lat = json.loads((tmp_path / f"latency_{tag}.json").read_text())
        p50[name] = {hop: lat[hop]["p50"] for hop in ("frame_to_features", "frame_to_action", "frame_to_setpoint")}
    action_hop = {k: v["frame_to_setpoint"] - v["frame_to_action"] for k, v in p50.items()}
    assert 45.0 <= action_hop["delayed"] - action_hop["plain"] <= 55.0, p50
    assert 45.0 <= p50["delayed"]["frame_to_features"] - p50["plain"]["frame_to_features"] <= 55.0, p50
    assert (tmp_path / "sweep_metrics.png").stat().st_size > 1000


@needs_netns
def test_deploy_runs_each_host_and_run_stack_attaches_to_them(tmp_path):
    """The real-machine path, with namespaces for machines: services.deploy --run on each host (its router, then its
    services, from certificates made once), and run_stack --attach from the root namespace drives an episode."""
    from services.certs import make_pki, topology_identities

    t = load(THREE)
    certs = make_pki(tmp_path / "certs", topology_identities(t))
    printed = subprocess.run([sys.executable, "-m", "services.deploy", str(THREE), "--host", "compute", "--certs", str(certs)],
                             capture_output=True, text=True, cwd=ROOT)
    assert printed.returncode == 0 and "--listen tls/10.213.0.2:7447" in printed.stdout and "router-2.key" in printed.stdout
    with Hosts(t, tag=f"d{os.getpid() % 10000}") as hosts:
        procs = [subprocess.Popen([*hosts.exec_prefix(h), sys.executable, "-m", "services.deploy", str(THREE), "--host", h.name, "--certs",
                                   str(certs), "--run", "--logs", str(tmp_path / h.name),
                                   *(["--service-args", "policy=--impl scripted"] if h.name == "compute" else [])],
                                  cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for h in t.hosts]
        try:
            out = subprocess.run([sys.executable, "-m", "services.run_stack", "--topology", str(THREE), "--attach", str(certs), "--episodes", "1",
                                  "--max-steps", "6", "--impl", "scripted", "--out", str(tmp_path / "run")], capture_output=True, text=True,
                                 timeout=300, cwd=ROOT)
            assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
            assert "attaching to the services already running" in out.stdout
            assert json.loads((tmp_path / "run" / "summary.json").read_text())["episodes"] == 1
            assert all(p.poll() is None for p in procs), "a host's deploy stopped when the driver left"
        finally:
            for p in procs:
                p.send_signal(signal.SIGINT)
            codes = [p.wait(30) for p in procs]
    assert codes == [130, 130, 130], [p.stdout.read()[-1000:] for p in procs if p.stdout]
    assert certs.is_dir() and (certs / "driver.key").is_file()  # attaching never removes the certificates it was given
