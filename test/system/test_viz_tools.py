"""System tests of recording, introspection, viewer topics and Foxglove: real processes.

Each test starts its processes with the test-wide environment (conftest.py: localhost
discovery, one domain id) and stops them, by their own ids, before it ends.
"""

import asyncio
import json
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers_bags import CLOCK, TRANSIENT_LOCAL, VOLATILE, clock_bytes, offered_qos
from helpers_processes import processes_mentioning, wait_for_stop_handlers, wait_for_text

from mstrack_world.bag import BagError, BagWriter, TopicSpec, bag_info, open_reader, read_messages
from mstrack_world.launcher import RunOptions, launch
from mstrack_world.player import LIVE_PUBLISHERS_WAIT_S
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.system

REPO = Path(__file__).resolve().parents[2]
TALKER = REPO / "test" / "helpers" / "talker.py"
MSTRACK = [sys.executable, "-m", "mstrack_world.cli"]
SCENARIO = str(REPO / "config" / "point_target.yaml")


def _start(cmd, **kwargs):
    return subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        **kwargs,
    )


def _stop(proc, sig=signal.SIGINT, timeout=15):
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _clean_shm():
    tool = Path(sys.executable).parent / "fastdds"
    if tool.exists():
        subprocess.run([str(tool), "shm", "clean"], capture_output=True, timeout=60, check=False)


def _wait_line(proc, text, timeout=30, stream="stdout"):
    """Read proc's stdout (or stderr) until a line contains `text`."""
    end = time.monotonic() + timeout
    pipe = getattr(proc, stream)
    while time.monotonic() < end:
        line = pipe.readline()
        if text in line:
            return
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no line with {text!r} on {stream}")


@pytest.fixture
def talker():
    proc = _start([sys.executable, str(TALKER), "/systest/data", "50"])
    yield proc
    _stop(proc)


def test_run_with_bag_records_every_topic_and_report_draws_it(run_dir):
    out = run_dir
    steps, nodes = 12, 4
    r = subprocess.run(
        [
            *MSTRACK,
            "run",
            SCENARIO,
            "--out",
            str(out),
            "--steps",
            str(steps),
            "--nodes",
            str(nodes),
            "--bag",
            "--quiet",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    info = bag_info(out / "bag")
    counts = {t.name: t.count for t in info.topics}
    assert counts["/clock"] == steps + 1  # every step and the final round
    assert counts["/mstrack/markers"] == steps
    assert counts["/mstrack/target"] == steps
    assert counts["/mstrack/radio/downlink"] == steps
    for i in range(nodes):
        assert counts[f"/mstrack/sensor_{i}/cmd_vel"] == steps
        assert counts[f"/mstrack/sensor_{i}/observation"] == steps + 2  # + final + end of run
    types = {t.name: t.msgtype for t in info.topics}
    assert types["/mstrack/markers"] == "visualization_msgs/msg/MarkerArray"
    assert types["/mstrack/estimate"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    frames = {
        m.header.frame_id
        for _, _, msg in read_messages(out / "bag", ["/mstrack/markers"])
        for m in msg.markers
    }
    assert frames == {"map"}
    r = subprocess.run(
        [*MSTRACK, "bag", "info", str(out / "bag")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "/mstrack/markers" in r.stdout and "Duration" in r.stdout
    r = subprocess.run(
        [*MSTRACK, "report", str(out), "--no-gif"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert (out / "snapshot.png").stat().st_size > 10_000
    # A second run into the same folder must not overwrite the bag, even with --overwrite.
    before = (out / "bag" / "bag.mcap").read_bytes()
    r = subprocess.run(
        [
            *MSTRACK,
            "run",
            SCENARIO,
            "--out",
            str(out),
            "--overwrite",
            "--steps",
            "2",
            "--bag",
            "--quiet",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "exists already" in r.stderr
    assert (out / "bag" / "bag.mcap").read_bytes() == before


def test_a_killed_mstrack_run_leaves_no_recorder_behind(run_dir):
    """SIGKILL of `mstrack run --bag` mid-run: the world and the sensor nodes end with the
    run, and the recorder, which never ends by itself, closes the bag and ends with its
    parent (it used to record for ever, holding its shared memory, the bag never closed)."""
    out = run_dir
    launcher = _start(
        [
            *MSTRACK,
            "run",
            SCENARIO,
            "--out",
            str(out),
            "--nodes",
            "4",
            "--steps",
            "40",
            "--set",
            "step_period_s=0.1",
            "--bag",
            "--quiet",
        ]
    )
    try:
        assert wait_for_text(out / "logs" / "world.log", "starting", timeout_s=120), "no start"
        time.sleep(1.0)  # about 10 steps of 0.1 s: the recorder has had a /clock
        launcher.kill()
        launcher.wait(timeout=30)
        deadline = time.monotonic() + 60
        while processes_mentioning(str(out)) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not processes_mentioning(str(out)), "processes of the killed run live on"
        info = bag_info(out / "bag")  # closed: metadata.yaml written, no reindex needed
        assert {t.name: t.count for t in info.topics}["/clock"] > 0
    finally:
        _stop(launcher)


def test_run_without_viz_publishes_no_viewer_topics(run_dir):
    out = run_dir
    r = subprocess.run(
        [
            *MSTRACK,
            "run",
            SCENARIO,
            "--out",
            str(out),
            "--steps",
            "5",
            "--nodes",
            "4",
            "--bag",
            "--no-viz",
            "--quiet",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    names = {t.name for t in bag_info(out / "bag").topics}
    assert "/clock" in names and "/mstrack/markers" not in names


def test_record_sigterm_closes_and_sigkill_loses_at_most_a_second(tmp_path, talker):
    closed = _start(
        [*MSTRACK, "record", "/systest/data", "-o", str(tmp_path / "closed"),
         "--discovery-timeout", "60"]
    )  # fmt: skip
    killed = _start([*MSTRACK, "record", "--all", "-o", str(tmp_path / "killed")])
    try:
        _wait_line(closed, "recording")
        _wait_line(killed, "recording")
        _wait_line(killed, "following /systest/data", stream="stderr")
        time.sleep(2.0)
        code = _stop(closed, signal.SIGTERM)
        assert code == 0, closed.stderr.read()[-3000:]
        killed.kill()
        killed.wait()
        kill_ns = time.time_ns()
    finally:
        _stop(closed)
        _stop(killed)
        _clean_shm()
    info = bag_info(tmp_path / "closed")
    assert info.topics[0].name == "/systest/data" and info.message_count > 20
    with pytest.raises(BagError, match="reindex"):
        bag_info(tmp_path / "killed")
    r = subprocess.run(
        [*MSTRACK, "bag", "reindex", str(tmp_path / "killed")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    stamps = [t for _, t, _ in read_messages(tmp_path / "killed", ["/systest/data"])]
    assert len(stamps) > 20
    assert (kill_ns - stamps[-1]) / 1e9 < 1.5  # at most about the last second is missing
    values = [m.data[0] for _, _, m in read_messages(tmp_path / "killed", ["/systest/data"])]
    assert values == sorted(values) and len(set(values)) == len(values)


RECORDER_SCRIPT = """
import sys, time
import mstrack_world.recorder as recorder
recorder.TEARDOWN_LIMIT_S = 1.0
if sys.argv[1] == "stuck":
    recorder.RecorderNode.destroy_node = lambda self: time.sleep(120)  # a teardown that never ends
code = recorder.main(sys.argv[2:])
time.sleep(2.0)  # a watchdog still armed would end the process here
print("returned", code, flush=True)
"""


def test_record_teardown_is_bounded_and_the_watchdog_ends_with_record(tmp_path, talker):
    """Once the bag is closed, a recorder teardown that blocks ends the process with code 1
    and the stacks after TEARDOWN_LIMIT_S, and the bag is whole; a teardown that finishes
    leaves no watchdog armed behind `record` (its caller lives on)."""
    procs = {
        how: _start([sys.executable, "-c", RECORDER_SCRIPT, how, "/systest/data", "-o",
                     str(tmp_path / how), "--discovery-timeout", "60"])
        for how in ("stuck", "fine")
    }  # fmt: skip
    try:
        for proc in procs.values():
            _wait_line(proc, "recording")
        # the bag must hold a message: 1 s was once too short for the recorder's reader to
        # match the talker's writer with make test and two other sessions on the 2 cores
        time.sleep(4.0)
        codes = {how: _stop(proc, signal.SIGTERM, timeout=30) for how, proc in procs.items()}
    finally:
        for proc in procs.values():
            _stop(proc)
        _clean_shm()
    out = {how: (proc.stdout.read(), proc.stderr.read()) for how, proc in procs.items()}
    assert codes["stuck"] == 1 and "Timeout" in out["stuck"][1], out["stuck"]
    assert "returned" not in out["stuck"][0]
    assert bag_info(tmp_path / "stuck").message_count > 0
    assert codes["fine"] == 0 and "returned 0" in out["fine"][0], out["fine"]


def test_record_sigterm_while_waiting_for_a_topic_exits_0_and_writes_nothing(tmp_path):
    out = tmp_path / "never"
    proc = _start(
        [*MSTRACK, "record", "/systest/absent", "-o", str(out), "--discovery-timeout", "60"]
    )
    try:
        assert wait_for_stop_handlers(proc, timeout_s=60), "it never caught SIGINT and SIGTERM"
        time.sleep(2.0)  # inside the 60 s wait for the topic
        code = _stop(proc, signal.SIGTERM)  # killed (-9) if the wait ignored it for 15 s
    finally:
        _stop(proc)
        _clean_shm()
    assert code == 0, proc.stderr.read()[-3000:]
    assert not out.exists()


def test_record_bad_input_exits_2_and_overwrites_nothing(tmp_path, talker):
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("recorded before")
    (tmp_path / "file").write_text("x")
    cases = [
        (["/systest/data", "-o", str(existing)], "exists already"),
        (
            ["/systest/nope", "-o", str(tmp_path / "new"), "--discovery-timeout", "1"],
            "does not exist",
        ),
        (["/systest/data", "-o", str(tmp_path / "file" / "bag")], "is a file, so"),
        (["-o", str(tmp_path / "none")], "--all"),
    ]
    for args, message in cases:
        r = subprocess.run(
            [*MSTRACK, "record", *args], cwd=REPO, capture_output=True, text=True, timeout=60
        )
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr, (args, r.stderr)
    assert (existing / "keep.txt").read_text() == "recorded before"
    assert not (tmp_path / "new").exists()


def test_topics_nodes_echo_hz(talker):
    def run(*args):
        return subprocess.run(
            [*MSTRACK, *args], cwd=REPO, capture_output=True, text=True, timeout=60
        )

    # each tool is a new process: discovery of the talker takes up to ~3 s idle, longer
    # loaded, so the waits that must succeed are generous (they end once it is found)
    r = run("echo", "/systest/data", "--once", "--timeout", "30")
    assert r.returncode == 0, r.stderr
    assert "data:" in r.stdout and r.stdout.rstrip().endswith("---")
    # topics and nodes wait a fixed time (default 4 s, Fast DDS's 3 s announcement period
    # and a margin); a loaded machine can take longer, and the listing is what is tested
    r = run("topics", "--wait", "10")
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("/systest/data"))
    assert "std_msgs/msg/Float64MultiArray" in line and "publishers: 1" in line
    r = run("nodes", "--wait", "10")
    assert "/test_talker" in r.stdout.split()
    r = run("nodes", "--wait", "0.5", "--domain-id", "231")  # a domain nobody uses
    assert r.returncode == 0 and not r.stdout and "no node found" in r.stderr, r.stderr
    r = run("hz", "/systest/data", "--duration", "3", "--timeout", "30")
    rates = [float(ln.split()[-1]) for ln in r.stdout.splitlines() if "average rate" in ln]
    assert rates and 25.0 < rates[-1] < 75.0, r.stdout
    r = run("echo", "/systest/nope", "--once", "--timeout", "1")
    assert r.returncode == 2 and "/systest/nope does not exist" in r.stderr
    r = run("echo", "/systest/data", "--domain-id", "999")
    assert r.returncode == 2 and "--domain-id" in r.stderr


def test_hz_says_no_new_messages_once_the_publisher_has_gone():
    """`mstrack hz` used to go on printing the last window's rate (50 Hz) every second after
    the topic's only publisher had ended; `ros2 topic hz` says "no new messages"."""
    talker = _start([sys.executable, str(TALKER), "/systest/ending", "50"])
    hz = _start([*MSTRACK, "hz", "/systest/ending", "--duration", "12", "--timeout", "60"])
    try:
        _wait_line(hz, "average rate", timeout=60)
        assert _stop(talker) is not None
        out, err = hz.communicate(timeout=60)
        lines = [ln for ln in out.splitlines() if ln.strip()]
        assert hz.returncode == 0, err
        assert lines[-1] == "no new messages", out  # the last second saw no message
    finally:
        _stop(talker)
        _stop(hz)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The Foxglove server refuses a subscription to a channel it does not know with a status
# message "Unknown channel ID: N". foxglove-sdk 0.30.3 once refused it for a channel it had
# just advertised (CI, /mstrack/markers: the client subscribes only to advertised ids), so
# the client here subscribes again when an advertised channel is refused.
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")
BOGUS_CHANNEL = 2**31 - 1


async def _foxglove_messages(port, wanted, timeout_s):
    import websockets

    end = time.monotonic() + timeout_s
    while True:
        try:
            ws = await websockets.connect(
                f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]
            )
            break
        except OSError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.3)
    channels, subscribed, got, unknown = {}, {}, {}, set()

    async def subscribe(chs):
        subs = []
        for ch in chs:
            sid = len(subscribed) + 1
            subscribed[sid] = ch
            subs.append({"id": sid, "channelId": ch["id"]})
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async with ws:
        # a channel id no server has: its answer says how a refused subscription is reported
        await ws.send(
            json.dumps(
                {"op": "subscribe", "subscriptions": [{"id": 0, "channelId": BOGUS_CHANNEL}]}
            )
        )
        while time.monotonic() < end and not (wanted <= set(got) and BOGUS_CHANNEL in unknown):
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.1, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                doc = json.loads(frame)
                if doc.get("op") == "advertise":
                    for ch in doc["channels"]:
                        channels[ch["id"]] = ch
                    await subscribe(doc["channels"])
                elif doc.get("op") == "status" and (
                    refused := UNKNOWN_CHANNEL.search(str(doc.get("message", "")))
                ):
                    cid = int(refused.group(1))
                    unknown.add(cid)
                    if cid in channels:  # advertised, then refused (foxglove-sdk race): again
                        await asyncio.sleep(0.2)
                        await subscribe([channels[cid]])
            elif frame[0] == 0x01:
                (sid,) = struct.unpack_from("<I", frame, 1)
                ch = subscribed[sid]
                got.setdefault(ch["topic"], (ch, 0))
                got[ch["topic"]] = (ch, got[ch["topic"]][1] + 1)
    assert BOGUS_CHANNEL in unknown, "the server did not report the unknown channel"
    return got


def test_a_foxglove_bridge_that_cannot_listen_ends_the_launch_at_once(run_dir, capsys):
    """A bridge that fails at start (its port taken after `mstrack run` checked it, here
    taken all along and `launch` called without the check) ends the launch with exit code 1
    and the bridge's own reason, before any other process starts, instead of leaving the
    world waiting startup_timeout_s for it. (Without a look at the bridge's exit the launch
    would give up after BRIDGE_START_TIMEOUT_S with "did not listen", not the reason: the
    message tells promptness without a clock.)"""
    scenario = load_scenario(SCENARIO, {"nodes": 4, "steps": 5, "startup_timeout_s": 30.0})
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        code = launch(scenario, run_dir, quiet=True, options=RunOptions(foxglove_port=port))
    err = capsys.readouterr().err
    assert code == 1, err
    assert "the Foxglove bridge" in err and f"cannot listen on 127.0.0.1:{port}" in err, err
    assert "after the run" not in err, err  # told once
    assert not (run_dir / "logs" / "world.log").exists()


def test_foxglove_serves_the_run(run_dir):
    port = _free_port()
    run = _start(
        [
            *MSTRACK,
            "run",
            SCENARIO,
            "--out",
            str(run_dir),
            "--steps",
            "100000",
            "--nodes",
            "4",
            "--foxglove",
            "--foxglove-port",
            str(port),
            "--quiet",
        ]
    )
    try:
        got = asyncio.run(_foxglove_messages(port, {"/mstrack/markers", "/clock"}, timeout_s=60.0))
    finally:
        _stop(run, timeout=30)
    assert "/mstrack/markers" in got and "/clock" in got, got.keys()
    markers, _count = got["/mstrack/markers"]
    assert markers["encoding"] == "cdr" and markers["schemaEncoding"] == "ros2msg"
    assert markers["schemaName"] == "visualization_msgs/msg/MarkerArray"


def _write_bag(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """A bag of two topics: /systest/clock, 10 messages 0.1 s apart (volatile), and
    /systest/latched, one message offered transient local; returns what it holds."""
    bag = BagWriter(path)
    content = {"/systest/clock": [], "/systest/latched": []}
    for topic, durability in (("/systest/clock", VOLATILE), ("/systest/latched", TRANSIENT_LOCAL)):
        bag.add_topic(TopicSpec(topic, CLOCK, "", (offered_qos(durability=durability, depth=1),)))
    t0 = 1_000_000_000_000
    content["/systest/latched"].append((t0, clock_bytes(99, 7)))
    for k in range(10):
        content["/systest/clock"].append((t0 + 100_000_000 * k, clock_bytes(k, 7)))
    for topic, rows in content.items():
        for stamp, data in rows:
            bag.write(topic, stamp, data)
    bag.close()
    return content


def test_bag_play_publishes_the_recorded_bytes_at_the_recorded_pace(tmp_path):
    """`mstrack bag play --rate 2` of a bag written here, recorded again by `mstrack record`:
    the same messages byte for byte and in order, a latched topic published transient
    local, and no faster than the recorded pace allows (0.9 s recorded, 0.45 s at rate 2:
    a lower bound only, a loaded machine is slower); --loop plays again until SIGINT."""
    content = _write_bag(tmp_path / "bag")
    replayed = tmp_path / "replayed"
    recorder = _start([*MSTRACK, "record", "/systest/clock", "/systest/latched",
                       "-o", str(replayed), "--discovery-timeout", "30"])  # fmt: skip
    try:
        player = subprocess.run(
            [*MSTRACK, "bag", "play", str(tmp_path / "bag"), "--rate", "2", "--delay", "10"],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert player.returncode == 0, player.stderr
        assert "played 11 messages of 2 topics" in player.stdout, player.stdout
        time.sleep(1.0)
        assert _stop(recorder) == 0, recorder.stderr.read()[-3000:]
    finally:
        _stop(recorder)
        _clean_shm()
    got = {t: [(s, bytes(m)) for tt, s, m in _raw_messages(replayed) if tt == t] for t in content}
    for topic, rows in content.items():
        assert [data for _, data in got[topic]] == [data for _, data in rows], topic
    stamps = [s for s, _ in got["/systest/clock"]]
    assert (stamps[-1] - stamps[0]) / 1e9 >= 0.9 * 0.45
    qos = {t.name: t.offered_qos for t in bag_info(replayed).topics}
    assert qos["/systest/latched"][0].durability.name == "TRANSIENT_LOCAL"
    assert qos["/systest/clock"][0].durability.name == "VOLATILE"

    looping = _start([*MSTRACK, "bag", "play", str(tmp_path / "bag"), "--rate", "10",
                      "--loop", "--delay", "0"])  # fmt: skip
    try:
        # past the start-up (a Ctrl-C before it is "interrupted while starting") and the
        # look for live publishers of the bag's topics, then passes of about 0.09 s each
        assert wait_for_stop_handlers(looping, timeout_s=60), "it never caught SIGINT"
        time.sleep(LIVE_PUBLISHERS_WAIT_S + 2.0)
        code = _stop(looping)
        out = looping.stdout.read()
    finally:
        _stop(looping)
        _clean_shm()
    assert code == 130, out
    passes = int(re.search(r"\((\d+) whole passes, then stopped", out).group(1))
    assert passes >= 2, out


def _raw_messages(path: Path):
    reader = open_reader(path)
    try:
        for conn, stamp, raw in reader.messages():
            yield conn.topic, stamp, raw
    finally:
        reader.close()


def test_bag_play_bad_input_exits_2_before_publishing(tmp_path):
    _write_bag(tmp_path / "bag")
    cases = [
        (["--topics", "/nope"], "has no topic /nope; its topics: /systest/clock, /systest/latched"),
        (["--rate", "0"], "--rate 0.0: allowed: a number > 0"),
        (["--delay", "-1"], "--delay -1.0: allowed: a number >= 0"),
    ]
    for extra, message in cases:
        r = subprocess.run([*MSTRACK, "bag", "play", str(tmp_path / "bag"), *extra],
                           cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 2 and message in r.stderr, (extra, r.stderr)
    r = subprocess.run([*MSTRACK, "bag", "play", str(tmp_path)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "is not a bag: it has no metadata.yaml" in r.stderr, r.stderr
