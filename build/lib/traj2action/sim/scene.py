"""MJCF assembly: table, lights, the five cameras, the Panda or the kinematic hand, and a task's objects.

The table top collides as a plane (box-plane contacts are far cheaper than box-box ones, which matters for
the ring segments); a box below it only gives the table its looks.

Scenes are built as XML text so a task only writes its own objects; the Panda ships as a standalone
model in ``assets/panda.xml`` whose sections are merged in here.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ASSETS = Path(__file__).resolve().parent / "assets"
TABLE_SIZE = (0.45, 0.6)  # half extents (x, y) of the table top, m
TABLE_CENTER = (0.5, 0.0)
STATIC_CAMERAS = ("left", "top", "side_left", "side_right")
ALL_CAMERAS = ("left", "ego", "top", "side_left", "side_right")
CAMERA_FOVY = 58.0  # degrees, every camera


@dataclass(frozen=True)
class StaticCamera:
    """A fixed camera given by position and look-at point in the world (robot base) frame."""

    name: str
    pos: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)


CAMERA_RIG = (
    StaticCamera("left", (0.45, 0.68, 0.62), (0.5, 0.0, 0.12)),
    StaticCamera("top", (0.5, 0.0, 1.15), (0.5, 0.0, 0.0), up=(1.0, 0.0, 0.0)),
    StaticCamera("side_left", (1.15, 0.45, 0.55), (0.5, 0.0, 0.05)),
    StaticCamera("side_right", (1.15, -0.45, 0.55), (0.5, 0.0, 0.05)),
)


def lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> tuple[float, ...]:
    """MuJoCo camera ``xyaxes`` (x right, y up, looking along -z) for a camera at pos looking at target."""
    pos, target, up = (np.asarray(v, dtype=np.float64) for v in (pos, target, up))
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"camera up vector {up.tolist()} is parallel to its viewing direction")
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    return (*right.round(6).tolist(), *cam_up.round(6).tolist())


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def base_xml(objects_xml: str, *, timestep: float) -> str:
    """World without an agent: floor, table, lights, static cameras and the task's objects."""
    cams = "\n".join(
        f'<camera name="{c.name}" pos="{_fmt(c.pos)}" xyaxes="{_fmt(lookat_xyaxes(c.pos, c.target, c.up))}"'
        f' fovy="{CAMERA_FOVY}"/>'
        for c in CAMERA_RIG
    )
    tx, ty = TABLE_CENTER
    hx, hy = TABLE_SIZE
    return f"""
<mujoco model="traj2action_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.8f}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light name="key" pos="0.6 0.3 2.0" dir="0 0 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.45 0.47 0.5 1"/>
    <geom name="table" type="plane" size="{hx} {hy} 0.01" pos="{tx} {ty} 0" rgba="0.62 0.5 0.38 1"
          friction="1 0.01 0.001"/>
    <geom name="table_edge" type="box" size="{hx} {hy} 0.02" pos="{tx} {ty} -0.0201" rgba="0.62 0.5 0.38 1"
          contype="0" conaffinity="0"/>
    <geom name="table_leg" type="box" size="{hx - 0.05} {hy - 0.05} 0.36" pos="{tx} {ty} -0.4"
          rgba="0.45 0.36 0.28 1" contype="0" conaffinity="0"/>
    {cams}
    {objects_xml}
  </worldbody>
</mujoco>
"""


def _merge(dst: ET.Element, src: ET.Element) -> None:
    """Append every child section of ``src`` (default, worldbody, contact, actuator, ...) into ``dst``."""
    for section in src:
        if section.tag == "compiler":
            continue
        target = dst.find(section.tag)
        if target is None:
            target = ET.SubElement(dst, section.tag)
        target.extend(list(section))


def build_xml(objects_xml: str, agent_xml: str, *, timestep: float) -> str:
    """The full scene: base world + an agent model (the Panda file's text, or the hand's)."""
    root = ET.fromstring(base_xml(objects_xml, timestep=timestep))
    _merge(root, ET.fromstring(agent_xml))
    return ET.tostring(root, encoding="unicode")


def panda_xml() -> str:
    """The shipped Panda plus its wrist ("ego") camera on the hand, looking past the fingers."""
    root = ET.fromstring((ASSETS / "panda.xml").read_text())
    hand = root.find(".//body[@name='hand']")
    pos = (0.07, 0.0, 0.015)
    xyaxes = lookat_xyaxes(pos, (0.0, 0.0, 0.14), up=(1.0, 0.0, 0.0))
    ET.SubElement(hand, "camera", name="ego", pos=_fmt(pos), xyaxes=_fmt(xyaxes), fovy=str(CAMERA_FOVY))
    return ET.tostring(root, encoding="unicode")
