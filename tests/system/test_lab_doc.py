"""docs/lab.md: every `bfly` command in its fenced blocks runs against the simulated robot.

The page's commands are taken as written and given the simulated robot in place of the
rig, by these rules (and nothing else):
- `lab.toml` is the page's TOML block with the rig's hardware swapped for the simulator's:
  [can] -> `bfly sim-robot` on slcan over 127.0.0.1 (for `bfly zero`: a simulated drive at
  rest on a virtual bus), [camera] source -> a rendered video of the ball on the frame;
- `bfly calibrate` gets rendered checkerboard shots (shots/*.png, plane.png);
- `bfly run --backend can ... --ball camera` -> `--backend sim` (the rendered camera);
- `--duration` is cut to 1.5 s; `bfly check` gets --non-interactive;
- `bfly sim-robot ... &` starts in the background on free ports, which replace the page's
  ports in the commands after it.
Each command must end with the exit code the page says (0 unless stated).
"""
import glob
import re
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from hal.can_bus import CanBusConfig
from sim_hal.camera import FrameRenderer, SimCameraConfig
from sim_hal.checkerboard import board_pose_in_plane, render_checkerboard
from sim_hal.can_drive import SimulatedDrive
from sim_hal.can_drive_config import SimDriveConfig
from sim_hal.plant_protocol import RigidFramePlant
from tools.cli import main
from sim_hal.scripted_motion import OrbitLikeMotion
from vision.capture import write_video
from vision.geometry import default_sim_calibration

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "lab.md"
BFLY = [sys.executable, "-m", "tools.cli"]
#: the exit code the page states for a command (by a word it contains), else 0
EXPECTED = {"--ball udp --ball-listen": 1, "--can-bus-off-at": 4}


def blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


def doc_commands(text: str) -> list[str]:
    return [ln.strip() for b in blocks(text, "sh") for ln in b.splitlines()
            if ln.strip().startswith("bfly ")]


def set_key(toml: str, section: str, key: str, value: str) -> str:
    """Replace `key = ...` inside [section] of a TOML text (the line must exist)."""
    head = re.search(rf"^\[{section}\]\n", toml, flags=re.M)
    nxt = re.search(r"^\[", toml[head.end():], flags=re.M)
    end = head.end() + (nxt.start() if nxt else len(toml) - head.end())
    body, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", toml[head.end():end], flags=re.M)
    assert n == 1, f"[{section}] {key} not in the page's TOML"
    return toml[:head.end()] + body + toml[end:]


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _render_inputs(tmp: Path) -> None:
    truth = default_sim_calibration()
    (tmp / "shots").mkdir()
    rng = np.random.default_rng(1)
    centre = np.array([4 * 0.02, 2.5 * 0.02, 0.0])
    for i in range(10):
        ang = np.radians([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-15, 15)])
        R, _ = cv2.Rodrigues(ang)
        t = -R @ centre + np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06),
                                    rng.uniform(0.45, 0.7)])
        rv, _ = cv2.Rodrigues(R)
        cv2.imwrite(str(tmp / "shots" / f"{i:02d}.png"),
                    render_checkerboard(truth, 9, 6, 0.02, rv.ravel(), t, seed=i))
    rv, tv = board_pose_in_plane(truth, (-0.09, 0.05), 0.0)
    cv2.imwrite(str(tmp / "plane.png"), render_checkerboard(truth, 9, 6, 0.02, rv, tv, seed=99))
    r = FrameRenderer(SimCameraConfig())
    m = OrbitLikeMotion(r.path)
    write_video(str(tmp / "cam.avi"), (r.render(k / 60.0, m, k) for k in range(150)), 60.0, "MJPG")


def _sim_argv(cmd: str, ports: dict) -> tuple[list[str], bool]:
    """The command's argv for the simulated robot (module doc rules); background flag."""
    for old, new in ports.items():
        cmd = cmd.replace(old, new)
    bg = cmd.endswith("&")
    argv = shlex.split(cmd.rstrip("& "))[1:]
    if argv[0] == "calibrate":
        argv = argv[:1] + sorted(glob.glob(argv[1])) + argv[2:]
    if argv[0] == "run" and "can" in argv:
        i = argv.index("--backend")
        argv[i + 1] = "sim"
        if "--ball" in argv:
            j = argv.index("--ball")
            del argv[j:j + 2]
    if "--duration" in argv and argv[0] != "sim-robot":
        argv[argv.index("--duration") + 1] = "1.5"
    if argv[0] == "check" and "--non-interactive" not in argv:
        argv.append("--non-interactive")
    if argv[0] == "fleet":
        argv.append("--quiet")
    return argv, bg


def test_every_command_of_the_bring_up_guide(tmp_path, monkeypatch):
    text = DOC.read_text()
    cmds = doc_commands(text)
    kinds = {c.split()[1] for c in cmds}
    assert {"calibrate", "zero", "check", "run", "fleet", "sim-robot"} <= kinds
    (toml,) = blocks(text, "toml")
    monkeypatch.chdir(tmp_path)
    _render_inputs(tmp_path)
    robot_tcp, robot_udp = _free_port(), _free_port(socket.SOCK_DGRAM)
    robot = subprocess.Popen(BFLY + ["sim-robot", "--listen", f"127.0.0.1:{robot_tcp}", "--ball-send",
                                     f"127.0.0.1:{robot_udp}", "--duration", "120"],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = set_key(set_key(toml, "can", "interface", '"slcan"'), "can", "channel",
                  f'"socket://127.0.0.1:{robot_tcp}"')
    sim = set_key(set_key(sim, "camera", "source", '"cam.avi"'), "camera", "backend", '"auto"')
    sim = set_key(set_key(sim, "camera", "fps_hz", "60.0"), "camera", "exposure_s", "0.0")
    drive_chan = f"labdoc-{time.monotonic_ns()}"
    zero = set_key(set_key(toml, "can", "interface", '"virtual"'), "can", "channel", f'"{drive_chan}"')
    background, ports = [], {}
    try:
        assert robot.stdout.readline().startswith("SIM_ROBOT_READY"), robot.stderr.read()
        for cmd in cmds:
            argv, bg = _sim_argv(cmd, ports)
            if bg:                                       # a sim-robot of the page's own
                page = re.findall(r"127\.0\.0\.1:(\d+)", cmd)
                for p, kind in zip(page, (socket.SOCK_STREAM, socket.SOCK_DGRAM)):
                    ports[f"127.0.0.1:{p}"] = f"127.0.0.1:{_free_port(kind)}"
                argv, _ = _sim_argv(cmd, ports)
                proc = subprocess.Popen(BFLY + argv + ["--duration", "60"], cwd=ROOT,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                background.append(proc)
                assert proc.stdout.readline().startswith("SIM_ROBOT_READY"), proc.stderr.read()
                continue
            if argv[0] == "zero":
                Path("lab.toml").write_text(zero)
                drive = SimulatedDrive(SimDriveConfig(encoder_offset_turns=0.1),
                                       RigidFramePlant(),
                                       CanBusConfig(interface="virtual", channel=drive_chan))
                drive.start_realtime()
                try:
                    rc = main(argv)
                finally:
                    drive.close()
            else:
                Path("lab.toml").write_text(sim)
                rc = main(argv)
            want = next((v for k, v in EXPECTED.items() if k in cmd), 0)
            assert rc == want, f"{cmd!r} -> bfly {' '.join(argv)}: exit {rc}, the page says {want}"
        assert Path("calib.json").exists()
    finally:
        for p in [robot] + background:
            p.terminate()
            p.communicate(timeout=10)
