"""MAVLink 2 message signing between the simulator and the controller, over real UDP on 127.0.0.1.

Each test runs its own :class:`sim.sitl.Sitl` in a thread (instances 40-49 belong to this file) over one
shared procedural world. Clients: the controller's :class:`mission.mavlink.client.MavLink`, ``aerolidar fly`` run
in-process, and raw pymavlink connections that send unsigned or wrongly signed commands.
"""
from __future__ import annotations

import json
import pathlib
import socket
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from mission.cli import fly as cli_fly
from mission.mavlink import signing
from mission.config import Config
from mission.mavlink.client import LinkTimeout, MavLink
from mission.mavlink.signing import SigningKeyError, load_key, write_key
from sim import cli_sim
from sim.sitl import Sitl, SitlThread

SPEEDUP = 5.0
KEY = bytes(range(7, 39))                      # 32 bytes; its hex and raw forms must never leak
WRONG_KEY = bytes(range(100, 132))


@pytest.fixture(scope="module")
def world():
    from sim.scene import make_scene
    from sim.world import World
    w = World(make_scene(Config().scene, 7), with_pybullet=False)
    yield w
    w.close()


@pytest.fixture
def key_file(tmp_path) -> pathlib.Path:
    path = tmp_path / "mavlink.key"
    write_key(path, KEY)
    return path


def _cfg(instance: int, **autopilot) -> Config:
    cfg = Config()
    cfg.autopilot.gcs_port = 14700 + instance            # keep the GCS stream off 14550
    for k, v in autopilot.items():
        setattr(cfg.autopilot, k, v)
    return cfg


def _sitl(world, instance: int, key: bytes | None, **autopilot) -> Sitl:
    return Sitl(_cfg(instance, **autopilot), instance=instance, speedup=SPEEDUP, world=world, lidar=False,
                signing_key=key, seed=3)


def _wait(pred, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _raw_client(instance: int, key: bytes | None = None):
    """A pymavlink connection that sends to the API link's listen port from its own socket."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{14580 + instance}", source_system=250, source_component=190)
    conn.auto_mavlink_version(b"\xfd")                      # MAVLink 2 from the first message
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True, link_id=3)
    return conn


def _arm_long(conn):
    return conn.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


def _no_ack_within(conn, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
        assert m is None, f"an ignored client got an answer: {m}"


# ---------------------------------------------------------------------- key files
def test_key_file_formats_and_refusals(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert load_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    write_key(hexed, KEY)
    assert oct(hexed.stat().st_mode & 0o777) == "0o600"
    assert load_key(hexed) == KEY
    fresh = write_key(tmp_path / "fresh.key")
    assert len(fresh) == 32 and load_key(tmp_path / "fresh.key") == fresh

    cases = {"missing": (None, 0o600, "does not exist"), "short": (KEY[:31], 0o600, "31 bytes"),
             "long": (KEY.hex().encode() + b"00", 0o600, "66 bytes"),
             "nothex": (b"z" * 64, 0o600, "not hexadecimal"), "shared": (KEY.hex().encode(), 0o640, "chmod 600"),
             "world": (KEY, 0o604, "group or others")}
    for name, (content, mode, fragment) in cases.items():
        path = tmp_path / f"{name}.key"
        if content is not None:
            path.write_bytes(content)
            path.chmod(mode)
        with pytest.raises(SigningKeyError, match=fragment) as e:
            load_key(path)
        assert name in str(e.value) and KEY.hex() not in str(e.value)
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_key(tmp_path)


def test_cli_refuses_bad_key_files_clearly(tmp_path, capfd, sim_instance):
    bad = tmp_path / "bad.key"
    bad.write_bytes(KEY.hex().encode())
    bad.chmod(0o644)
    assert cli_sim.main(["--instance", str(sim_instance), "--no-lidar", "--signing-key", str(bad)]) == 2
    err = capfd.readouterr().err
    assert "bad.key" in err and "group or others" in err and KEY.hex() not in err
    base = ["--connect", f"udpin:127.0.0.1:{14540 + sim_instance}", "--lidar", f"udp:127.0.0.1:{2368 + sim_instance}",
            "--out", str(tmp_path / "run")]
    assert cli_fly.main([*base, "--signing-key", str(tmp_path / "none.key")]) == 2
    assert "does not exist" in capfd.readouterr().err
    assert cli_fly.main([*base, "--require-signing"]) == 2
    assert "needs a key" in capfd.readouterr().err
    assert "--signing-key" in cli_fly.build_parser("fly").format_help()
    assert "64 hex" in cli_sim.build_parser("sim").format_help()


# ---------------------------------------------------------------------- signature check
def test_wrongly_signed_future_timestamp_does_not_lock_out_the_genuine_sender():
    def sender(key, ts):
        mav = M.MAVLink(None, 250, 190)
        signing.install(mav, key, link_id=3)
        mav.signing.timestamp = ts
        return mav

    receiver = M.MAVLink(None, 1, 1)
    receiver.robust_parsing = True
    signing.install(receiver, KEY, link_id=0)
    now = signing.now_timestamp()
    hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    forged = hb.pack(sender(WRONG_KEY, now + 10**12))
    genuine_mav = sender(KEY, now)
    genuine = hb.pack(genuine_mav)
    got = receiver.parse_buffer(bytearray(forged)) + receiver.parse_buffer(bytearray(genuine))
    assert [m.get_type() for m in got] == ["BAD_DATA", "HEARTBEAT"]
    assert got[0].reason == signing.REJECT_REASON and got[1].get_signed()
    replay = receiver.parse_buffer(bytearray(genuine))                 # the same frame again: a replay
    assert replay[0].get_type() == "BAD_DATA"
    unsigned = M.MAVLink(None, 250, 190)
    assert receiver.parse_buffer(bytearray(hb.pack(unsigned)))[0].get_type() == "BAD_DATA"
    later = hb.pack(genuine_mav)                                      # its next frame: newer timestamp
    assert receiver.parse_buffer(bytearray(later))[0].get_type() == "HEARTBEAT"


# ---------------------------------------------------------------------- simulator side
def test_signed_client_arms_and_everything_it_receives_is_signed(world, sim_instance):
    sitl = _sitl(world, sim_instance, KEY)
    with SitlThread(sitl):
        link = MavLink(f"udpin:127.0.0.1:{14540 + sim_instance}", signing_key=KEY, require_signing=True)
        try:
            assert link.wait_heartbeat(10.0).name == "px4"
            _wait(lambda: sitl.t > sitl.autopilot.cfg.gps_ready_s + 0.2, 10.0, "the GPS fix")
            link.arm()
            assert sitl.autopilot.armed and link.state.armed
            assert link.refused == 0
            signed = link.conn.mav.signing
            assert signed.goodsig_count > 5 and signed.badsig_count == 0 and signed.unsigned_count == 0
        finally:
            link.close()
        assert sitl.links[0].stats.refused == 0 and sitl.links[0].stats.received > 0


@pytest.mark.parametrize("client_key", [None, WRONG_KEY], ids=["unsigned", "wrong-key"])
def test_unsigned_or_wrongly_signed_commands_are_ignored_and_reported(world, sim_instance, client_key):
    instance = sim_instance
    sitl = _sitl(world, instance, KEY, signing_notice_s=5.0)
    with SitlThread(sitl):
        link = MavLink(f"udpin:127.0.0.1:{14540 + instance}", signing_key=KEY, require_signing=True)
        intruder = _raw_client(instance, client_key)
        try:
            link.wait_heartbeat(10.0)
            _wait(lambda: sitl.t > sitl.autopilot.cfg.gps_ready_s + 0.2, 10.0, "the GPS fix")
            t0 = sitl.t
            for _ in range(50):                                    # a flood: few notices, with the counts
                intruder.mav.send(_arm_long(intruder))
                intruder.mav.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
            _wait(lambda: sitl.links[0].stats.refused == 100, 5.0, "all 100 messages refused")
            _no_ack_within(intruder, 0.3)
            assert not sitl.autopilot.armed

            def notices() -> list[str]:
                return [t for (_, _, t) in list(link.statustexts) if t.startswith("Signing: ignored")]

            _wait(lambda: sum(int(t.split()[2]) for t in notices()) == 100, 5.0, "notices counting all 100")
            said = notices()
            assert all(t.endswith("on api") for t in said), said
            assert 1 <= len(said) <= 2 + (sitl.t - t0) // 5.0, (said, sitl.t - t0)   # one per 5 sim s at most
            assert sitl.links[0].peer[1] == 14540 + instance     # the intruder never became the peer
            link.arm()                                            # the signed client still commands
            assert sitl.autopilot.armed
        finally:
            intruder.close()
            link.close()


def test_replayed_signed_command_is_ignored(world, sim_instance):
    sitl = _sitl(world, sim_instance, KEY)
    with SitlThread(sitl):
        link = MavLink(f"udpin:127.0.0.1:{14540 + sim_instance}", signing_key=KEY, require_signing=True)
        sender = _raw_client(sim_instance, KEY)
        try:
            link.wait_heartbeat(10.0)
            _wait(lambda: sitl.t > sitl.autopilot.cfg.gps_ready_s + 0.2, 10.0, "the GPS fix")
            frame = _arm_long(sender).pack(sender.mav)
            sender.write(frame)
            _wait(lambda: sitl.autopilot.armed, 5.0, "the signed arm")
            sitl.autopilot.disarm()
            before = sitl.links[0].stats.refused
            sender.write(frame)                                   # captured and replayed
            _wait(lambda: sitl.links[0].stats.refused == before + 1, 3.0, "the replay refused")
            time.sleep(0.2)
            assert not sitl.autopilot.armed
        finally:
            sender.close()
            link.close()


# ---------------------------------------------------------------------- controller side
def test_controller_requiring_signing_refuses_an_unsigned_simulator(world, key_file, tmp_path, capfd, sim_instance):
    sitl = _sitl(world, sim_instance, None)
    with SitlThread(sitl):
        said: list[str] = []
        link = MavLink(f"udpin:127.0.0.1:{14540 + sim_instance}", signing_key=KEY, require_signing=True,
                       on_refused=said.append)
        try:
            with pytest.raises(LinkTimeout, match=r"signed HEARTBEAT.*refused \d+ unsigned"):
                link.wait_heartbeat(1.5)
            assert link.dialect is None and link.refused > 0
            assert len(said) == 1 and "refusing unsigned" in said[0]
        finally:
            link.close()
        capfd.readouterr()
        out = tmp_path / "run"
        code = cli_fly.main(["--connect", f"udpin:127.0.0.1:{14540 + sim_instance}",
                             "--lidar", f"udp:127.0.0.1:{2368 + sim_instance}", "--out", str(out),
                             "--signing-key", str(key_file), "--require-signing", "--set", "fly.heartbeat_timeout_s=1.5"])
        printed = capfd.readouterr()
    assert code == 1
    text = printed.out + printed.err
    assert "refusing unsigned" in text and "signed HEARTBEAT" in text
    assert KEY.hex() not in text and KEY.hex().upper() not in text
    assert not sitl.autopilot.armed


def test_signed_fly_cli_arms_and_the_key_never_leaks(world, key_file, tmp_path, capfd, sim_instance):
    sitl = _sitl(world, sim_instance, KEY)
    out = tmp_path / "run"
    with SitlThread(sitl):
        code = cli_fly.main(["--connect", f"udpin:127.0.0.1:{14540 + sim_instance}",
                             "--lidar", f"udp:127.0.0.1:{2368 + sim_instance}", "--out", str(out),
                             "--signing-key", str(key_file), "--require-signing", "--steps", "1",
                             "--set", "mdp.altitude_m=4", "--set", "mdp.min_altitude_m=2",
                             "--set", "autopilot.land_speed_m_s=1.5", "--set", "fly.lidar_silence_s=0.5",
                             "--set", "fly.scan_timeout_s=0.5"])
        printed = capfd.readouterr()
    text = printed.out + printed.err
    assert code == 5, text[-2000:]                                # armed, took off, no LIDAR: held and landed
    assert "Armed by external command" in text and "signing on" in text
    assert sitl.links[0].stats.refused == 0
    tlogs = list(out.rglob("*.tlog"))
    assert tlogs
    blob = b"".join(p.read_bytes() for p in tlogs)
    for secret in (KEY, KEY.hex().encode(), KEY.hex().upper().encode()):
        assert secret not in blob
        assert secret.decode("latin-1") not in text
    for p in out.rglob("*"):
        if p.is_file():
            assert KEY.hex().encode() not in p.read_bytes(), p
    conn = mavutil.mavlink_connection(str(tlogs[0]))          # read back, verifying every signature
    conn.auto_mavlink_version(b"\xfd")
    conn.setup_signing(KEY, sign_outgoing=False)
    texts, kinds = [], {"signed": 0, "refused": 0}
    while (m := conn.recv_match()) is not None:
        if m.get_type() == "BAD_DATA":
            kinds["refused"] += 1
            continue
        kinds["signed"] += bool(m.get_signed())
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
    assert kinds["signed"] > 10 and kinds["refused"] == 0, kinds
    assert any("Armed" in t for t in texts)
    assert not any(KEY.hex()[:12] in t for t in texts)


def test_sim_cli_signs_with_a_key_file_and_never_prints_it(key_file, sim_instance):
    import signal

    from sim.launcher import SimProcess
    instance = sim_instance
    sim = SimProcess(instance, 5, args=["--no-lidar", "--duration", "60", "--signing-key", str(key_file),
                                        "--set", f"autopilot.gcs_port={14700 + instance}"])
    with sim:
        sim.wait_ready(90)
        link = MavLink(sim.api_address, signing_key=KEY, require_signing=True)
        intruder = _raw_client(instance)
        try:
            link.wait_heartbeat(10.0)
            intruder.mav.send(_arm_long(intruder))
            _wait(lambda: any(t.startswith("Signing: ignored") for (_, _, t) in link.statustexts), 5.0, "the notice")
            assert not link.state.armed and link.refused == 0
        finally:
            intruder.close()
            link.close()
        status = sim.stop(signal.SIGTERM, 20)
    text = "\n".join(sim.lines)
    assert status == 0, text
    assert "MAVLink signing on (key file" in text and "stopped after" in text
    assert KEY.hex() not in text and KEY.hex().upper() not in text


def test_doctor_signs_with_the_companion_key_and_reads_a_signed_autopilot(world, key_file, tmp_path, sim_instance):
    """``aerolidar doctor`` uses fly.signing_key_file: a signed simulator obeys its requests; with the
    wrong key (and require_signing) it fails the heartbeat row instead."""
    from mission.flight import doctor
    instance = sim_instance
    cfg = Config()
    cfg.fly.signing_key_file, cfg.fly.require_signing = str(key_file), True
    with SitlThread(_sitl(world, instance, KEY)):
        rows, _ = doctor.mavlink_checks(f"udpin:127.0.0.1:{14540 + instance}", cfg, 10.0, 0.0)
        by_name = {r.name: r for r in rows}
        assert by_name["MAVLink heartbeat"].status == doctor.PASS, by_name["MAVLink heartbeat"]
        # AUTOPILOT_VERSION is only sent when asked: a passing firmware row means the signed request was obeyed
        assert by_name["firmware"].status == doctor.PASS, by_name["firmware"]
        wrong = tmp_path / "wrong.key"
        write_key(wrong, WRONG_KEY)
        cfg.fly.signing_key_file = str(wrong)
        rows, _ = doctor.mavlink_checks(f"udpin:127.0.0.1:{14540 + instance}", cfg, 3.0, 0.0)
        assert {r.name: r for r in rows}["MAVLink heartbeat"].status == doctor.FAIL


# ---------------------------------------------------------------------- replays (MAVLink 2 spec rules)
class _Capture:
    """A tlog stand-in that keeps every frame the link wrote (sent and received), in order."""

    def __init__(self):
        self.frames: list[bytes] = []

    def write(self, buf) -> None:
        self.frames.append(bytes(buf))

    def from_system(self, sysid: int) -> list[bytes]:
        return [f for f in self.frames if f[0] == 0xFD and f[5] == sysid]


def _blast(frames: list[bytes], port: int) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for f in frames:
            s.sendto(f, ("127.0.0.1", port))
            time.sleep(0.0005)
    finally:
        s.close()


def test_signing_clock_follows_real_time_never_decreases_and_survives_restarts(tmp_path):
    path = tmp_path / "k.key.sim0.timestamp"
    clock = signing.SigningClock(path)
    a = clock.value
    assert abs(a - signing.now_timestamp()) < 100_000                 # within 1 s of real time (10 µs units)
    clock.value = a + 10 ** 9                                         # an accepted incoming timestamp ahead of us
    assert clock.value >= a + 10 ** 9
    clock.value = 5                                                   # never decreases
    assert clock.value >= a + 10 ** 9
    time.sleep(0.02)
    b = clock.value
    clock.close()
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    again = signing.SigningClock(path)                                # clean restart: floor = the saved value
    assert again.floor >= b and again.value > again.floor
    unclean = signing.SigningClock(path)                              # `again` never closed (kill -9):
    assert unclean.floor >= again.floor + 100_000                     # one save interval of margin on top
    path.write_text("garbage")                                        # a corrupt file: nothing older than now
    t = signing.now_timestamp()
    assert signing.SigningClock(path).floor >= t


def test_captured_signed_frames_are_refused_on_every_link_and_after_a_restart(world, sim_instance, tmp_path):
    """Frames a signed controller sent (ARM among them), replayed to the same link, to the other link, and
    to a restarted simulator with the same key: 100 % refused, never armed; the simulator's own frames
    replayed to the controller (running, then restarted) are refused as well."""
    state = tmp_path / "sim.timestamp"
    fly_state = tmp_path / "fly.timestamp"
    api, gcs = 14580 + sim_instance, 18570 + sim_instance
    cap = _Capture()
    sitl = Sitl(_cfg(sim_instance), instance=sim_instance, speedup=SPEEDUP, world=world, lidar=False,
                signing_key=KEY, signing_state_file=str(state), seed=3)
    with SitlThread(sitl):
        link = MavLink(f"udpin:127.0.0.1:{14540 + sim_instance}", signing_key=KEY, require_signing=True, tlog=cap,
                       signing_state_file=fly_state)
        try:
            link.wait_heartbeat(10.0)
            _wait(lambda: sitl.t > sitl.autopilot.cfg.gps_ready_s + 0.2, 10.0, "the GPS fix")
            link.arm()
            link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,))
            _wait(lambda: not sitl.autopilot.armed, 3.0, "the disarm")
            ours = cap.from_system(245)
            theirs = cap.from_system(1)
            assert len(ours) >= 2 and len(theirs) > 20
            refused0 = link.refused
            _blast(theirs[-20:], 14540 + sim_instance)                 # the simulator's frames, replayed to us
            _wait(lambda: link.refused >= refused0 + 20, 3.0, "the controller refusing 20 replays")
        finally:
            link.close()
        for port in (api, gcs):                                        # same link, then the other link
            before = sitl.signing.rejected["replay"]
            _blast(ours, port)
            _wait(lambda b=before: sitl.signing.rejected["replay"] == b + len(ours), 3.0, f"{len(ours)} replays refused")
            time.sleep(0.1)
            assert not sitl.autopilot.armed
    assert json.loads(state.read_text())["clean"] is True
    restarted = Sitl(_cfg(sim_instance), instance=sim_instance, speedup=SPEEDUP, world=world, lidar=False,
                     signing_key=KEY, signing_state_file=str(state), seed=3)
    with SitlThread(restarted):
        for port in (api, gcs):
            _blast(ours, port)
        _wait(lambda: restarted.signing.rejected["signed before restart"] == 2 * len(ours), 3.0, "replays refused")
        time.sleep(0.1)
        assert not restarted.autopilot.armed and restarted.links[0].stats.received == 0
        assert sum(restarted.signing.rejected.values()) == 2 * len(ours)
    again = MavLink(f"udpin:127.0.0.1:{14540 + sim_instance}", signing_key=KEY, require_signing=True,
                    signing_state_file=fly_state)                     # the controller restarted, no simulator
    try:
        _blast(theirs, 14540 + sim_instance)
        _wait(lambda: again.refused == len(theirs), 3.0, "every replayed simulator frame refused")
        assert again.dialect is None
    finally:
        again.close()
