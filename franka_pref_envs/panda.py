"""The Franka Panda, built from the kinematics and collision meshes that robosuite ships.

robosuite's Python runtime does not work with current MuJoCo, so we never import it: the package
is located with ``importlib.util.find_spec`` and only its MJCF and STL files are read.

What we keep from robosuite's ``robots/panda/robot.xml`` and ``grippers/panda_gripper.xml``:
body frames, joint axes and ranges, inertials, and the STL collision meshes. What we change:

* the torque motors are replaced by position actuators on the seven arm joints (stiffness from
  the MJX Panda of MuJoCo Menagerie, joint damping near critical for robosuite's inertials, so a
  target is reached in ~0.5 s without ringing; force limits 87 N m on joints 1-4 as on the real
  arm, 30 N m on the wrist, above the real 12 N m because robosuite's wrist inertias are
  placeholders ten times too large and would otherwise make the wrist crawl);
* the two fingers are coupled by an equality constraint and driven by one position actuator
  on a tendon; the policy's binary command opens or closes them;
* the high-poly OBJ visual meshes are dropped: the (low-poly) collision meshes are drawn, which is
  enough at 128x128 pixels (see ``triangle_count``). ``link1.stl`` alone has 12.5k faces, so every
  mesh is replaced by its convex hull (MuJoCo computes the hull when a mesh has vertices and no
  faces); collision already uses the hulls, so what is drawn is exactly what collides.
* collisions: only the hand, the finger pads and the forearm links touch the world (bit 2 of
  ``contype``); links never collide with each other or with the table top.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import xml.etree.ElementTree as ET

import numpy as np

# Joint limits of the seven arm joints (rad), from robosuite's robot.xml.
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
# Home pose: gripper above the table in front of the robot, pointing down.
HOME_QPOS = np.array([0.0, -0.15, 0.0, -2.2, 0.0, 2.05, np.pi / 4], dtype=np.float64)
# Action scale: a in [-1, 1] maps to HOME_QPOS + a * ACTION_SCALE (clipped to the joint range).
ACTION_SCALE = np.array([1.2, 1.0, 1.0, 1.2, 1.5, 1.2, 1.5], dtype=np.float64)
# Finger opening per finger (m): open and closed targets of the gripper actuator.
FINGER_OPEN = 0.04
FINGER_CLOSED = 0.0

KP = (1000, 1000, 750, 750, 300, 300, 300)
KV = (100, 100, 60, 60, 20, 20, 20)  # joint damping (N m s / rad), see module docstring

# Collision bits: bit 1 (value 1) world/objects, bit 2 (value 2) robot.
ROBOT_CONTYPE = 2
ROBOT_CONAFFINITY = 0


class AssetError(RuntimeError):
    """The robosuite assets (the Panda meshes) cannot be found."""


@functools.lru_cache(maxsize=1)
def robosuite_assets() -> str:
    """Folder ``robosuite/models/assets`` of the installed robosuite, without importing it."""
    override = os.environ.get("FRANKA_PREF_ROBOSUITE_ASSETS")
    if override:
        if not os.path.isdir(override):
            raise AssetError(f"FRANKA_PREF_ROBOSUITE_ASSETS={override!r} is not a folder")
        return override
    spec = importlib.util.find_spec("robosuite")
    if spec is None or not spec.submodule_search_locations:
        raise AssetError(
            "robosuite is not installed; it provides the Panda meshes: pip install robosuite "
            "(or point FRANKA_PREF_ROBOSUITE_ASSETS at a copy of robosuite/models/assets)"
        )
    folder = os.path.join(list(spec.submodule_search_locations)[0], "models", "assets")
    if not os.path.isfile(os.path.join(folder, "robots", "panda", "robot.xml")):
        raise AssetError(f"robosuite found but its Panda assets are missing under {folder}")
    return folder


def _read_stl_vertices(path: str) -> np.ndarray:
    """Unique vertices of a binary or ASCII STL file."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:5] == b"solid" and b"facet" in data[:512]:
        verts = [
            [float(v) for v in line.split()[1:4]]
            for line in data.decode("ascii", "replace").splitlines()
            if line.strip().startswith("vertex")
        ]
        arr = np.asarray(verts, dtype=np.float64)
    else:
        n = int(np.frombuffer(data[80:84], dtype="<u4")[0])
        rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
        tri = np.frombuffer(data[84 : 84 + n * rec.itemsize], dtype=rec)
        arr = tri["v"].reshape(-1, 3).astype(np.float64)
    # Snap to a 4 mm grid before MuJoCo takes the hull: finely tessellated round parts (link1)
    # otherwise keep thousands of hull faces; 2 mm of shape error is invisible at 128 px.
    return np.unique(np.round(arr / 0.004) * 0.004, axis=0)


def _hull_mesh_xml(name: str, path: str) -> str:
    verts = _read_stl_vertices(path)
    return f'<mesh name="{name}" vertex="{" ".join(f"{v:.6f}" for v in verts.ravel())}"/>'


# the gripper's centre between the fingertips (the "eef" body's site); invisible
GRIP_SITE_XML = '<site name="grip_site" pos="0 0 0" size="0.005" rgba="1 0 0 0" group="3"/>'


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _copy_body(src: ET.Element, indent: int = 0) -> str:
    """Re-emit a robosuite body with its frame, inertial, joints and collision geoms only."""
    attrs = {k: src.get(k) for k in ("name", "pos", "quat") if src.get(k) is not None}
    # gravcomp: gravity is cancelled on the robot's bodies, so the position actuators track their
    # targets without steady-state sag (a real Panda's controller compensates gravity too).
    out = ["<body " + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + ' gravcomp="1">']
    for child in src:
        tag = child.tag
        if tag == "inertial":
            out.append(ET.tostring(child, encoding="unicode").strip())
        elif tag == "joint":
            name = child.get("name")
            if name in ARM_JOINTS:
                i = ARM_JOINTS.index(name)
                out.append(
                    f'<joint name="{name}" axis="{child.get("axis")}" range="{child.get("range")}" '
                    f'limited="true" damping="{KV[i]}" armature="0.1"/>'
                )
            else:  # finger slides
                out.append(
                    f'<joint name="{name}" type="slide" axis="{child.get("axis")}" '
                    f'range="{child.get("range")}" limited="true" damping="10" armature="0.01"/>'
                )
        elif tag == "geom":
            if child.get("group") == "1" or child.get("type") != "mesh" and "pad" not in (child.get("name") or ""):
                continue
            g = dict(child.attrib)
            g.pop("group", None)
            g.update(
                contype=str(ROBOT_CONTYPE), conaffinity=str(ROBOT_CONAFFINITY), group="0",
                material="panda_white" if "finger" not in g.get("name", "") else "panda_grey",
            )
            if "pad" in g.get("name", ""):
                g.update(rgba="0.2 0.2 0.2 1", friction="2 0.05 0.0001", condim="4")
                g.pop("material")
            if g.get("mesh") in ("link0", "link1", "link2"):
                # the base and shoulder never reach the task objects: no collision at all
                g.update(contype="0")
            out.append("<geom " + " ".join(f'{k}="{v}"' for k, v in g.items()) + "/>")
        elif tag == "body":
            out.append(_copy_body(child, indent + 1))
        elif tag == "site" and child.get("name") == "grip_site":
            out.append(GRIP_SITE_XML)
    out.append("</body>")
    return "\n".join(out)


@functools.lru_cache(maxsize=1)
def panda_parts() -> tuple[str, str, str]:
    """(asset XML, body XML, actuator/tendon/equality XML) of the Panda, to be placed in a scene.

    The robot's base sits at the world origin and faces +y (MetaWorld's convention: the table
    extends along +y away from the robot)."""
    root = robosuite_assets()
    robot = ET.parse(os.path.join(root, "robots", "panda", "robot.xml")).getroot()
    grip = ET.parse(os.path.join(root, "grippers", "panda_gripper.xml")).getroot()

    assets = []
    for name in [f"link{i}" for i in range(8)]:
        assets.append(_hull_mesh_xml(name, os.path.join(root, "robots", "panda", "meshes", f"{name}.stl")))
    for name in ("hand", "finger"):
        assets.append(_hull_mesh_xml(name, os.path.join(root, "grippers", "meshes", "panda_gripper", f"{name}.stl")))
    assets.append('<material name="panda_white" rgba="0.92 0.92 0.93 1" specular="0.3"/>')
    assets.append('<material name="panda_grey" rgba="0.35 0.35 0.38 1" specular="0.3"/>')

    link0 = robot.find("./worldbody/body/body[@name='link0']")
    gripper = grip.find("./worldbody/body[@name='right_gripper']")
    arm = ET.fromstring(ET.tostring(link0))
    hand = arm.find(".//body[@name='right_hand']")
    for cam in list(hand):
        if cam.tag == "camera":
            hand.remove(cam)
    hand.append(ET.fromstring(ET.tostring(gripper)))
    # the gripper's visual geoms are dropped in _copy_body; its "eef" body carries grip_site
    body = (
        '<body name="panda_base" pos="0 0 0" quat="0.7071068 0 0 0.7071068">\n'
        + _copy_body(arm)
        + "\n</body>"
    )
    ranges = {j.get("name"): j.get("range") for j in robot.iter("joint")}
    ctrl = "\n".join(
        f'<position name="act_{j}" joint="{j}" kp="{KP[i]}" ctrlrange="{ranges[j]}" '
        f'forcerange="{"-87 87" if i < 4 else "-30 30"}"/>'
        for i, j in enumerate(ARM_JOINTS)
    )
    actuators = (
        "<tendon><fixed name=\"grip_split\">"
        '<joint joint="finger_joint1" coef="0.5"/><joint joint="finger_joint2" coef="-0.5"/>'
        "</fixed></tendon>\n"
        '<equality><joint joint1="finger_joint1" joint2="finger_joint2" polycoef="0 -1 0 0 0" '
        'solref="0.005 1"/></equality>\n'
        "<actuator>\n" + ctrl + "\n"
        f'<position name="act_gripper" tendon="grip_split" kp="300" ctrlrange="{FINGER_CLOSED} {FINGER_OPEN}" '
        'forcerange="-40 40"/>\n</actuator>'
    )
    return "\n".join(assets), body, actuators


def triangle_count(model) -> int:
    """Triangles MuJoCo draws for the robot (mesh faces of the geoms in group 0)."""
    total = 0
    for g in range(model.ngeom):
        if model.geom_type[g] == 7 and model.geom_dataid[g] >= 0:  # mjGEOM_MESH
            total += int(model.mesh_facenum[model.geom_dataid[g]])
    return total
