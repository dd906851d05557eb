#!/usr/bin/env python3
"""A camera and a robot for vs-controller, in Python (iceoryx2 0.10, no other package).

It plays vs-camera (`--camera`) and vs-robot (`--robot`), or both, against the real
vs-controller, using only what docs/INTERFACE.md states: the ctypes structs generated from the
Rust types (vservo_msgs.py, with their layout fingerprints), the service names and settings,
one notification per published sample, the increment's meaning (SE(3) exponential map, then
eq 16 on the right of the flange pose) and the timing rules.

The scene is the one of vservo's configs: the robot starts at robot.toml's `[sim]` pose, the
camera sees camera.toml's `[sim_points]` target through its `[intrinsics]` and `[distortion]`,
both with the hand-eye matrix of robot.toml. Every command received is written to `--log` as a
JSON line with the bit patterns of its decoded floats.

    python3 vs_peer.py --camera --robot --prefix vservo_ --root /run/user/1000/vservo
"""

import argparse
import ctypes
import json
import math
import signal
import struct
import sys
import time
import tomllib
from pathlib import Path

import iceoryx2 as iox2

import vservo_msgs as msg

HERE = Path(__file__).resolve().parent


# ---- rigid motions: (R as 3 row lists, t as a list) ----


def mat_mul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def mat_vec(a, v):
    return [sum(a[i][k] * v[k] for k in range(3)) for i in range(3)]


def transpose(a):
    return [[a[j][i] for j in range(3)] for i in range(3)]


def compose(p, q):
    """p · q."""
    (ra, ta), (rb, tb) = p, q
    return mat_mul(ra, rb), [x + y for x, y in zip(mat_vec(ra, tb), ta)]


def inverse(p):
    r, t = p
    rt = transpose(r)
    return rt, [-x for x in mat_vec(rt, t)]


def skew(w):
    return [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]


def add(a, b, s=1.0):
    return [[a[i][j] + s * b[i][j] for j in range(3)] for i in range(3)]


IDENTITY = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def se3_exp(v, w):
    """The SE(3) exponential map of the twist (v, w): docs/INTERFACE.md, "The increment"."""
    theta = math.sqrt(sum(x * x for x in w))
    wx = skew(w)
    wx2 = mat_mul(wx, wx)
    t2 = theta * theta
    if theta < 1e-6:
        sinc, a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    else:
        sinc = math.sin(theta) / theta
        a, b = (1.0 - math.cos(theta)) / t2, (theta - math.sin(theta)) / (t2 * theta)
    # Rodrigues: R = I + sin θ/θ [w]x + (1 − cos θ)/θ² [w]x²; V = I + a [w]x + b [w]x².
    rot = add(add(IDENTITY, wx, sinc), wx2, a)
    vm = add(add(IDENTITY, wx, a), wx2, b)
    return rot, mat_vec(vm, v)


def nearest_rotation(m):
    """The orthogonal polar factor of m (what vs-robot uses for a calibrated hand-eye block)."""
    r = [row[:] for row in m]
    for _ in range(50):
        det = (r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
               - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
               + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]))
        cof = [[(r[(i + 1) % 3][(j + 1) % 3] * r[(i + 2) % 3][(j + 2) % 3]
                 - r[(i + 1) % 3][(j + 2) % 3] * r[(i + 2) % 3][(j + 1) % 3]) / det
                for j in range(3)] for i in range(3)]
        # inverse-transpose = cofactor matrix / det
        r = [[0.5 * (r[i][j] + cof[i][j]) for j in range(3)] for i in range(3)]
    return r


def rpy(roll, pitch, yaw):
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in rad."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch),
                              math.sin(pitch), math.cos(yaw), math.sin(yaw))
    return [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]


def quat_xyzw(r):
    tr = r[0][0] + r[1][1] + r[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s, s / 4]
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2]) * 2
        q = [s / 4, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s, (r[2][1] - r[1][2]) / s]
    elif r[1][1] > r[2][2]:
        s = math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2]) * 2
        q = [(r[0][1] + r[1][0]) / s, s / 4, (r[1][2] + r[2][1]) / s, (r[0][2] - r[2][0]) / s]
    else:
        s = math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1]) * 2
        q = [(r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, s / 4, (r[1][0] - r[0][1]) / s]
    return q


# ---- iceoryx2 ----


class Stream:
    """A vservo stream: publish-subscribe plus event service of one name, vservo's settings."""

    def __init__(self, node, payload):
        spec = msg.SERVICES[payload]
        name = iox2.ServiceName.new(spec["name"])
        self.name = spec["name"]
        self.payload = payload
        self.buffer = spec["subscriber_max_buffer_size"]
        self.ps = (node.service_builder(name).publish_subscribe(payload)
                   .max_publishers(spec["max_publishers"])
                   .max_subscribers(spec["max_subscribers"])
                   .history_size(spec["history_size"])
                   .subscriber_max_buffer_size(self.buffer)
                   .enable_safe_overflow(True)
                   .open_or_create())
        self.ev = node.service_builder(name).event().open_or_create()

    def sender(self):
        return self.ps.publisher_builder().create(), self.ev.notifier_builder().create()

    def receiver(self):
        sub = self.ps.subscriber_builder().buffer_size(self.buffer).create()
        return sub, self.ev.listener_builder().create()


NOTIFY = True


def send(port, value):
    """Publish, then notify once: docs/INTERFACE.md's event rule."""
    publisher, notifier = port
    publisher.send_copy(value)
    if NOTIFY:
        notifier.notify()


def bits(x):
    return struct.unpack("<Q", struct.pack("<d", x))[0]


# ---- the two roles ----


class Robot:
    def __init__(self, cfg, hand_eye, session):
        sim = cfg["sim"]
        r = rpy(*[math.radians(a) for a in sim["initial_rpy_deg"]])
        self.pose = (r, [x / 1000.0 for x in sim["initial_translation_mm"]])
        self.m_ex = hand_eye
        self.session = session
        self.seq = 0
        self.last_cmd = 0
        self.cmd_session = 0
        self.executed = 0
        self.settled_ns = time.monotonic_ns()
        self.rejected = {"deadline": 0, "invalid": 0, "sequence": 0}

    def on_command(self, c, now):
        v, w = list(c.translation_m), list(c.rotation_rad)
        if not all(math.isfinite(x) for x in v + w + [c.k, getattr(c, "lambda")]):
            self.rejected["invalid"] += 1
            return
        if now > c.deadline_ns:
            self.rejected["deadline"] += 1
            return
        if c.session_ns == self.cmd_session and c.header.seq <= self.last_cmd:
            self.rejected["sequence"] += 1
            return
        if not c.hold:
            # Eq 16: T_e = M_ex · exp(ξ) · M_ex⁻¹, on the right of the flange pose. The motion
            # is instant: the next RobotState shows it done.
            t_e = compose(compose(self.m_ex, se3_exp(v, w)), inverse(self.m_ex))
            self.pose = compose(self.pose, t_e)
        self.last_cmd, self.cmd_session = c.header.seq, c.session_ns
        self.executed += 1
        self.settled_ns = time.monotonic_ns()

    def state(self):
        self.seq += 1
        s = msg.RobotState()
        s.session_ns = self.session
        s.translation_m[:] = self.pose[1]
        s.rotation_xyzw[:] = quat_xyzw(self.pose[0])
        s.last_command_seq = self.last_cmd
        s.command_session_ns = self.cmd_session
        s.settled_ns = self.settled_ns
        s.executed = self.executed
        s.rejected_deadline = self.rejected["deadline"]
        s.rejected_invalid = self.rejected["invalid"]
        s.rejected_sequence = self.rejected["sequence"]
        s.motion_state = msg.MotionState.SETTLED
        s.header.seq = self.seq
        s.header.stamp_ns = time.monotonic_ns()
        return s


class Camera:
    def __init__(self, cfg, hand_eye, session):
        self.k = cfg["intrinsics"]
        self.d = cfg["distortion"]
        self.points = cfg["sim_points"]["target_points_m"]
        self.margin = cfg["sim_points"]["margin_px"]
        self.m_ex = hand_eye
        self.session = session
        self.seq = 0

    def frame(self, flange, state_seq):
        """The frame seen from the flange pose `flange`, captured after RobotState `state_seq`."""
        capture = time.monotonic_ns()
        r, t = inverse(compose(flange, self.m_ex))
        f = msg.FeatureFrame()
        k, d = self.k, self.d
        n_valid = 0
        for i, p in enumerate(self.points):
            xc, yc, zc = [a + b for a, b in zip(mat_vec(r, p), t)]
            x, y = xc / zc, yc / zc
            r2 = x * x + y * y
            radial = 1 + d["k1"] * r2 + d["k2"] * r2 * r2
            xd = x * radial + 2 * d["p1"] * x * y + d["p2"] * (r2 + 2 * x * x)
            yd = y * radial + d["p1"] * (r2 + 2 * y * y) + 2 * d["p2"] * x * y
            u, v = k["kx"] * xd + k["u0"], k["ky"] * yd + k["v0"]
            inside = (zc > 0 and self.margin <= u <= k["width"] - self.margin
                      and self.margin <= v <= k["height"] - self.margin)
            f.normalized[i][:] = [x, y]
            f.pixels[i][:] = [u, v]
            f.valid[i] = 1 if inside else 0
            n_valid += f.valid[i]
        f.point_count = len(self.points)
        f.status = (msg.FrameStatus.OK if n_valid == len(self.points)
                    else msg.FrameStatus.PARTIAL if n_valid else msg.FrameStatus.LOST)
        self.seq += 1
        f.session_ns = self.session
        f.frame_seq = self.seq
        f.robot_state_seq = state_seq
        f.capture_ns = capture
        f.detect_ns = time.monotonic_ns()
        f.publish_ns = time.monotonic_ns()
        # Timing rule: capture_ns ≤ detect_ns ≤ publish_ns ≤ header.stamp_ns.
        f.header.seq = self.seq
        f.header.stamp_ns = time.monotonic_ns()
        return f


def check_layouts():
    """Each struct's type name, computed from its own fields, is the Rust types'."""
    bad = [f"{cls.__name__}: {cls.type_name()} != {name}"
           for cls, name in msg.EXPECTED_TYPE_NAMES.items() if cls.type_name() != name]
    if bad:
        sys.exit("layouts differ from the Rust types: " + "; ".join(bad))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera", action="store_true", help="play vs-camera")
    ap.add_argument("--robot", action="store_true", help="play vs-robot")
    ap.add_argument("--prefix", default="vservo_", help="the system's iceoryx2 prefix")
    ap.add_argument("--root", required=True, help="the system's iceoryx2 root path")
    ap.add_argument("--config-dir", default=str(HERE.parent.parent / "config"))
    ap.add_argument("--log", help="JSON lines: every command received, decoded")
    ap.add_argument("--frame-period-ms", type=float, default=50.0)
    ap.add_argument("--state-period-ms", type=float, default=10.0)
    ap.add_argument("--max-seconds", type=float, default=120.0)
    ap.add_argument("--no-notify", action="store_true",
                    help="break the event rule (publish without notifying), to see it counted")
    args = ap.parse_args()
    global NOTIFY
    NOTIFY = not args.no_notify
    if not (args.camera or args.robot):
        ap.error("play --camera, --robot or both")
    check_layouts()
    cfg_dir = Path(args.config_dir)
    camera_cfg = tomllib.loads((cfg_dir / "camera.toml").read_text())
    robot_cfg = tomllib.loads((cfg_dir / "robot.toml").read_text())
    he = robot_cfg["hand_eye"]
    hand_eye = (nearest_rotation(he["rotation"]), [x / 1000.0 for x in he["translation_mm"]])

    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(args.prefix)
    config.global_cfg.root_path = iox2.Path.new(args.root.rstrip("/") + "/")
    node = (iox2.NodeBuilder.new().config(config)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled).create(iox2.ServiceType.Ipc))
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))

    session = time.monotonic_ns()
    robot = Robot(robot_cfg, hand_eye, session) if args.robot else None
    camera = Camera(camera_cfg, hand_eye, session) if args.camera else None
    streams = {}
    if robot:
        streams["command"] = Stream(node, msg.PoseCommand)
        streams["state"] = Stream(node, msg.RobotState)
        commands, command_events = streams["command"].receiver()
        state_out = streams["state"].sender()
    if camera:
        streams["features"] = Stream(node, msg.FeatureFrame)
        frame_out = streams["features"].sender()
        if not robot:
            streams["state"] = Stream(node, msg.RobotState)
            states, _ = streams["state"].receiver()
    log = open(args.log, "w", encoding="utf-8") if args.log else None

    flange, state_seq = (robot.pose if robot else None), 0
    start = time.monotonic()
    next_state = next_frame = time.monotonic_ns()
    received = 0
    while not stop and time.monotonic() - start < args.max_seconds:
        now = time.monotonic_ns()
        if robot:
            wait_ns = max(0, min(next_state, next_frame if camera else next_state) - now)
            # (iceoryx2 0.10's timed_wait(0) blocks for good: poll instead.)
            try:
                if wait_ns > 0:
                    command_events.timed_wait(iox2.Duration.from_nanos(wait_ns))
                else:
                    command_events.try_wait()
            except iox2.ListenerWaitError:
                pass  # a signal (SIGTERM: `stop` is set) interrupted the wait
            while (sample := commands.receive()) is not None:
                c = msg.PoseCommand.from_buffer_copy(bytes(sample.payload().contents))
                received += 1
                robot.on_command(c, time.monotonic_ns())
                if log:
                    log.write(json.dumps({
                        "seq": c.header.seq, "stamp_ns": c.header.stamp_ns,
                        "session_ns": c.session_ns, "frame_seq": c.frame_seq,
                        "hold": c.hold,
                        "translation_m": [bits(x) for x in c.translation_m],
                        "rotation_rad": [bits(x) for x in c.rotation_rad],
                        "k": bits(c.k), "lambda": bits(getattr(c, "lambda")),
                    }) + "\n")
                    log.flush()
        else:
            time.sleep(max(0, next_frame - now) / 1e9)
        now = time.monotonic_ns()
        if robot and now >= next_state:
            s = robot.state()
            send(state_out, s)
            flange, state_seq = robot.pose, s.header.seq
            next_state += int(args.state_period_ms * 1e6)
        if camera and now >= next_frame:
            if not robot:
                while (sample := states.receive()) is not None:
                    s = sample.payload().contents
                    flange = (quat_to_matrix(list(s.rotation_xyzw)), list(s.translation_m))
                    state_seq = s.header.seq
            if flange is not None:
                send(frame_out, camera.frame(flange, state_seq))
            next_frame += int(args.frame_period_ms * 1e6)
    if log:
        log.close()
    print(json.dumps({"commands": received, "frames": camera.seq if camera else 0,
                      "states": robot.seq if robot else 0}), flush=True)


def quat_to_matrix(q):
    x, y, z, w = q
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]


if __name__ == "__main__":
    main()
