"""The diagram as SVG (``mfi-drake diagram``) and the Meshcat HTML replay
(``mfi-drake simulate --meshcat-html``), mfi_drake/visualize.py and mfi_drake/simulation.py.

Meshcat's ``StaticHtml`` embeds every scene command as a base64 msgpack payload
(``fetch("data:application/octet-binary;base64,...")`` fed to ``handle_command_bytearray``);
the replay test decodes them (a minimal msgpack reader below: the package is not a
dependency) and checks the arm's geometry and its recorded motion against the log.
"""

import base64
import re
import struct
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from mfi_drake.robot import panda
from mfi_drake.run import visualize
from mfi_drake.run.cli import main

SYSTEMS = ("estimator", "replanner", "target_model", "compensator", "controller", "ft_sensor",
           "plant")


def _svg_texts(path) -> set[str]:
    root = ET.parse(path).getroot()
    assert root.tag.endswith("svg")
    return {(element.text or "").strip() for element in root.iter()
            if element.tag.endswith("text")}


# -- diagram -----------------------------------------------------------------------------------
def test_diagram_svg_names_the_systems(tmp_path):
    out = tmp_path / "c1.svg"
    assert main(["diagram", "--scenario", "case1", "--controller", "c1", "--out", str(out)]) == 0
    texts = _svg_texts(out)
    for name in SYSTEMS:
        assert f"name={name}" in texts, name
    # the algorithm classes and the signals between them are readable too
    assert "mfi_drake.control.estimator.system.RlsEnvironmentEstimator" in texts
    assert "mfi_drake.control.model_reaching.system.RobustModelReachingController" in texts
    assert {"Ke_hat", "x_r", "F_ext", "tau", "z", "s"} <= texts


def test_diagram_depth_and_controller(tmp_path):
    out = tmp_path / "c2.svg"
    assert main(["diagram", "--scenario", "case2", "--controller", "c2", "--out", str(out),
                 "--depth", "1"]) == 0
    texts = _svg_texts(out)
    assert "name=c2" in texts and "name=station" in texts  # the controller Diagram and station
    assert "name=estimator" not in texts          # neither is expanded at depth 1
    assert "name=plant" not in texts
    assert main(["diagram", "--scenario", "case2", "--controller", "c2", "--out",
                 str(tmp_path / "c2_2.svg"), "--depth", "2"]) == 0
    texts = _svg_texts(tmp_path / "c2_2.svg")
    assert "name=estimator" in texts and "name=plant" in texts
    assert "name=replanner" not in texts          # c2 has no replanning


def test_diagram_bad_arguments_exit_2(tmp_path):
    args = ["diagram", "--scenario", "case1", "--controller", "c1"]
    assert main(args + ["--out", str(tmp_path / "x.png")]) == 2
    assert main(args + ["--out", str(tmp_path / "x.svg"), "--depth", "0"]) == 2
    assert main(["diagram", "--scenario", "nowhere", "--controller", "c1",
                 "--out", str(tmp_path / "x.svg")]) == 2
    assert not list(tmp_path.iterdir())


def test_diagram_without_a_renderer_fails_clearly(tmp_path, monkeypatch, capsys):
    def no_dot():
        raise visualize.RenderError("no dot renderer found: install the 'graphviz-pure' "
                                    "package")

    monkeypatch.setattr(visualize, "find_dot", no_dot)
    out = tmp_path / "x.svg"
    assert main(["diagram", "--scenario", "case1", "--controller", "c1", "--out", str(out)]) == 1
    assert "cannot render the diagram" in capsys.readouterr().err
    assert not out.exists()


def test_renderer_is_installed_and_reports_bad_dot():
    dot = visualize.find_dot()          # graphviz-pure comes with the package's dependencies
    assert dot
    assert "<svg" in visualize.svg_text("digraph { a -> b }")
    with pytest.raises(visualize.RenderError):
        visualize.svg_text("digraph { this is not dot")


# -- Meshcat replay ----------------------------------------------------------------------------
def _msgpack(data: bytes):
    value, _ = _decode(data, 0)
    return value


def _decode(b, i):  # one branch per msgpack type
    c = b[i]
    i += 1
    if c <= 0x7F:
        return c, i
    if c >= 0xE0:
        return c - 0x100, i
    if 0x80 <= c <= 0x8F:
        return _map(b, i, c & 0x0F)
    if 0x90 <= c <= 0x9F:
        return _array(b, i, c & 0x0F)
    if 0xA0 <= c <= 0xBF:
        n = c & 0x1F
        return b[i:i + n].decode(), i + n
    if c == 0xC0:
        return None, i
    if c in (0xC2, 0xC3):
        return c == 0xC3, i
    if c == 0xCA:
        return struct.unpack(">f", b[i:i + 4])[0], i + 4
    if c == 0xCB:
        return struct.unpack(">d", b[i:i + 8])[0], i + 8
    if 0xCC <= c <= 0xCF:
        size = 1 << (c - 0xCC)
        return int.from_bytes(b[i:i + size], "big"), i + size
    if 0xD0 <= c <= 0xD3:
        size = 1 << (c - 0xD0)
        return int.from_bytes(b[i:i + size], "big", signed=True), i + size
    if 0xD4 <= c <= 0xD8:                            # fixext: (type, data)
        n = 1 << (c - 0xD4)
        return ("ext", b[i], bytes(b[i + 1:i + 1 + n])), i + 1 + n
    sizes = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xC7: 1, 0xC8: 2, 0xC9: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4,
             0xDC: 2, 0xDD: 4, 0xDE: 2, 0xDF: 4}
    if c not in sizes:
        raise ValueError(f"msgpack type byte {c:#x}")
    size = sizes[c]
    n = int.from_bytes(b[i:i + size], "big")
    i += size
    if c in (0xDC, 0xDD):
        return _array(b, i, n)
    if c in (0xDE, 0xDF):
        return _map(b, i, n)
    if c in (0xC7, 0xC8, 0xC9):                      # ext: type byte, then data
        return ("ext", b[i], bytes(b[i + 1:i + 1 + n])), i + 1 + n
    data = bytes(b[i:i + n])
    return (data.decode() if c >= 0xD9 else data), i + n


def _array(b, i, n):
    out = []
    for _ in range(n):
        value, i = _decode(b, i)
        out.append(value)
    return out, i


def _map(b, i, n):
    out = {}
    for _ in range(n):
        key, i = _decode(b, i)
        out[key], i = _decode(b, i)
    return out, i


def _replay_commands(html: str) -> list[dict]:
    blobs = re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", html)
    return [_msgpack(base64.b64decode(blob)) for blob in blobs]


@pytest.fixture(scope="module")
def replay_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "run"
    assert main(["simulate", "--scenario", "case1", "--controller", "c1", "--duration", "0.4",
                 "--out", str(out), "--meshcat-html"]) == 0
    return out


def test_replay_html_holds_the_arm_geometry(replay_run):
    html = (replay_run / "replay.html").read_text()
    assert html.lstrip().startswith("<!DOCTYPE html>")
    assert "<script" in html and "handle_command_bytearray" in html
    # self-contained: no script or style sheet fetched from elsewhere
    assert not re.search(r"<script[^>]*\bsrc=|<link[^>]*\bhref=", html)
    commands = _replay_commands(html)
    objects = {c["path"]: c["object"] for c in commands if c["type"] == "set_object"}
    geometry = {}
    for path, obj in objects.items():
        body = path.split("/drake/visualizer/")[-1].split("/")
        name = body[1] if body[0] == "panda" else body[0]
        geometry.setdefault(name, set()).update(g["type"] for g in obj["geometries"])
    for link in [f"panda_link{i}" for i in range(8)] + ["ft_sensor", "tool"]:
        assert "CylinderGeometry" in geometry.get(link, set()), link
    assert "SphereGeometry" in geometry["tool"]                   # the spherical tip
    assert "BoxGeometry" in geometry["surface_visual"]            # the compliant surface
    radii = [g["radius"] for path, obj in objects.items() if path.startswith(
        "/drake/visualizer/panda/tool/") for g in obj["geometries"]
        if g["type"] == "SphereGeometry"]
    assert radii == [pytest.approx(panda.TOOL_TIP_RADIUS)]


def test_replay_animation_is_the_logged_motion(replay_run):
    commands = _replay_commands((replay_run / "replay.html").read_text())
    (animation,) = [c for c in commands if c["type"] == "set_animation"]
    by_path = {a["path"]: a["clip"] for a in animation["animations"]}
    assert {f"/drake/visualizer/panda/panda_link{i}" for i in range(8)} <= set(by_path)
    clip = by_path["/drake/visualizer/panda/tool"]
    fps = clip["fps"]
    (track,) = [tr for tr in clip["tracks"] if tr["name"] == ".position"]
    frames = np.array([key["time"] for key in track["keys"]], float)
    positions = np.array([key["value"] for key in track["keys"]], float)
    assert len(frames) >= int(0.4 * fps)            # 30 frames per second over 0.4 s

    log = np.load(replay_run / "run.npz")
    plant = panda.MakeControllerPlant("G")
    context = plant.CreateDefaultContext()
    tool = plant.GetBodyByName(panda.TOOL_BODY)
    expected = []
    for frame in frames:
        k = int(np.argmin(np.abs(log["t"] - frame / fps)))
        plant.SetPositions(context, log["q"][k])
        expected.append(plant.EvalBodyPoseInWorld(context, tool).translation())
    # the replay's tool frames are the logged motion (to the 1 ms log spacing at <= 0.1 m/s)
    np.testing.assert_allclose(positions, np.array(expected), atol=2e-4)
    assert np.linalg.norm(positions[-1] - positions[0]) > 1e-3     # and the arm moved
