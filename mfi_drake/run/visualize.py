"""Pictures of a run: the whole control diagram as SVG, and Meshcat (live or an HTML replay).

:func:`AddMeshcatVisualizer` adds Drake's ``MeshcatVisualizer`` (with ``StartMeshcat()`` in a
notebook, a live view; recorded, the replay ``simulate --meshcat-html`` writes, with the contact
force drawn as an arrow and the camera on the tool's path). The SVG is
``Diagram.GetGraphvizString`` rendered by the ``graphviz-pure`` package's ``dot`` (a
dependency) or a Graphviz ``dot`` on the PATH.
"""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from pydrake.systems.framework import Diagram


def AddMeshcatVisualizer(builder, station, meshcat, publish_period: float = 1.0 / 30.0):
    """Adds a ``MeshcatVisualizer`` of ``station`` (a MakeStation Diagram in ``builder``) to
    ``meshcat`` (a ``pydrake.geometry.Meshcat``, e.g. ``StartMeshcat()``); returns it."""
    from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams

    return MeshcatVisualizer.AddToBuilder(
        builder, station.GetOutputPort("query_object"), meshcat,
        MeshcatVisualizerParams(publish_period=publish_period))


class RenderError(RuntimeError):
    """The diagram could not be rendered (no dot program, or dot failed)."""


def find_dot() -> str:
    """Path of a dot renderer: graphviz-pure next to this Python, on PATH, or Graphviz's dot."""
    beside = Path(sys.executable).parent / "graphviz-pure"
    for candidate in (str(beside) if beside.exists() else None,
                      shutil.which("graphviz-pure"), shutil.which("dot")):
        if candidate:
            return candidate
    raise RenderError("no dot renderer found: install the 'graphviz-pure' package "
                      "(pip install graphviz-pure) or Graphviz's 'dot'")


def diagram_dot(diagram: Diagram, max_depth: int | None = None) -> str:
    """DOT text of ``diagram`` (subdiagrams expanded to ``max_depth`` levels)."""
    if max_depth is None:
        return diagram.GetGraphvizString()
    return diagram.GetGraphvizString(max_depth=max_depth)


def svg_text(dot_text: str, timeout: float = 120.0) -> str:
    """Renders DOT text to SVG text. Where dot's spline router fails (``triangulation
    failed``, seen on the run diagram's many-input log ``Multiplexer``), the edges are drawn
    as straight lines instead (``-Gsplines=line``)."""
    dot = find_dot()
    for options in ([], ["-Gsplines=line"]):
        try:
            result = subprocess.run([dot, "-Tsvg", *options], input=dot_text,
                                    capture_output=True, text=True, timeout=timeout,
                                    check=False)
        except (OSError, subprocess.TimeoutExpired) as error:
            raise RenderError(f"{dot} failed: {error}") from None
        if result.returncode == 0 and "<svg" in result.stdout:
            break
    if result.returncode != 0 or "<svg" not in result.stdout:
        message = result.stderr.strip().splitlines()[:1]
        raise RenderError(f"{dot} could not render the diagram: {' '.join(message)}")
    return result.stdout


#: Arrow length per newton of contact force in the replay (10 N: 10 cm).
ARROW_METRES_PER_NEWTON = 0.01


def add_contact_force_arrows(builder, station, meshcat):
    """Draws the contact force on the tool in ``meshcat`` (recorded with the replay)."""
    from pydrake.multibody.meshcat import ContactVisualizer, ContactVisualizerParams

    params = ContactVisualizerParams()
    params.publish_period = 1.0 / 30.0
    params.newtons_per_meter = 1.0 / ARROW_METRES_PER_NEWTON
    params.force_threshold = 0.1
    return ContactVisualizer.AddToBuilder(builder, station.GetOutputPort("contact_results"),
                                          station.GetOutputPort("query_object"), meshcat, params)


def frame_the_tool(meshcat, waypoints, normal) -> tuple[np.ndarray, np.ndarray]:
    """Points the replay's camera at the middle of the tool's desired path, from 0.6 m away
    across the surface normal and a little above; returns (camera, target) in world."""
    points = np.asarray(waypoints, float)
    target = 0.5 * (points.min(axis=0) + points.max(axis=0))
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    side = np.cross(n, [1.0, 0.0, 0.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(n, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    camera = target + 0.55 * side + 0.25 * n + np.array([0.3, 0.0, 0.0])
    meshcat.SetCameraPose(camera, target)
    return camera, target
