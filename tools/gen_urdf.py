#!/usr/bin/env python3
"""Write ``urdf/comanip_robot.urdf``: a Mecanum platform with two LBR iiwa 7 R800 arms.

The shipped URDF is exactly the output of this script with its default arguments; a unit test
(``tests/unit/test_model.py``) regenerates it and compares, so edit the parameters here, not the
URDF by hand::

    python tools/gen_urdf.py                       # rewrite urdf/comanip_robot.urdf
    python tools/gen_urdf.py --left 0.3 0.25 0.5 0 0 0 --out /tmp/robot.urdf
    python tools/gen_urdf.py --print-hold          # also print the closed-form holding pose

Frames (REP-103: x forward, y left, z up):

* ``base_link``: platform frame, origin on the floor below the platform centre. The platform is a
  1.2 m x 0.8 m box whose top deck is at z = 0.5 m.
* ``<arm>_link_0``: arm base (KUKA "flange of the robot base"), placed by the mount pose
  ``(x, y, z, roll, pitch, yaw)`` of the fixed joint ``<arm>_mount`` in ``base_link``.
* ``<arm>_link_1`` .. ``<arm>_link_7``: moved by ``<arm>_joint_a1`` .. ``<arm>_joint_a7``.
  In the zero configuration the arm stands straight up along the arm base z axis; axes
  A1/A3/A5/A7 = +z, A2/A6 = +y, A4 = -y (so A2 > 0 leans forward and A4 < 0 folds the forearm
  further forward, as on the real arm's usual "elbow up" pose).
* ``<arm>_flange``: the media flange, 1.266 m above the arm base in the zero configuration.
* ``<arm>_tcp``: vacuum-tool TCP, ``TCP_OFFSET_M`` = 0.10 m along the flange z axis, same
  orientation as the flange. The tool's mass is NOT in the URDF: it is calibrated and lives in
  ``config/tools/``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

# --- Platform (ours; its mass does not enter the arms' model) -------------------------------
PLATFORM_SIZE_M = (1.2, 0.8, 0.5)  # length x width x deck height [m]
PLATFORM_MASS_KG = 300.0

# --- LBR iiwa 7 R800: KUKA LBR iiwa 7 R800 spec sheet / public datasheet figures -------------
# Axis heights above the arm base in the stretched pose (datasheet dimension drawing):
# A2 at 0.340 m, A4 at 0.740 m, A6 at 1.140 m, flange at 1.266 m.
#
# Link frames and inertials: LBR-Stack, lbr_fri_ros2_stack, lbr_description/urdf/iiwa7/
# iiwa7_description.xacro (Apache-2.0; figures extracted from KUKA's CAD model), read at commit
# 218d723. We take its numbers (facts), not its file. Its frames differ from the datasheet
# drawing only where that drawing says nothing: the coaxial axes A1/A3/A5/A7 sit at 0.1475,
# 0.5475, 0.9475 and 1.231 m, and the frames of link_2, link_4 and link_6 sit 10.5, 10.5 and
# 70.7 mm beside the arm's axis along their own joint axis (y); each offset is undone by the next
# joint's, so the TCP kinematics are the datasheet's exactly, while the centres of mass below are
# expressed in these frames.
# Origin of joint a_i in the frame of link_(i-1) [m] (all joints: rpy = 0):
JOINT_ORIGINS_M = (
    (0.0, 0.0, 0.1475),
    (0.0, -0.0105, 0.1925),
    (0.0, 0.0105, 0.2075),
    (0.0, 0.0105, 0.1925),
    (0.0, -0.0105, 0.2075),
    (0.0, -0.0707, 0.1925),
    (0.0, 0.0707, 0.091),
)
FLANGE_ORIGIN_M = (0.0, 0.0, 0.035)  # media flange in the link_7 frame [m]
JOINT_Z_M = tuple(round(sum(o[2] for o in JOINT_ORIGINS_M[:i + 1]), 9) for i in range(7))
A2_Z_M, A4_Z_M, A6_Z_M, A7_Z_M = JOINT_Z_M[1], JOINT_Z_M[3], JOINT_Z_M[5], JOINT_Z_M[6]
FLANGE_Z_M = round(A7_Z_M + FLANGE_ORIGIN_M[2], 9)
JOINT_AXES = ((0, 0, 1), (0, 1, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1))
# Range of motion A1..A7 [deg] (datasheet): +-170, +-120, +-170, +-120, +-170, +-120, +-175.
JOINT_LIMITS_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
# Max. torque A1..A7 [Nm] (datasheet): 176, 176, 110, 110, 110, 40, 40 -> URDF effort.
JOINT_TORQUES_NM = (176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0)
# Max. velocity A1..A7 [deg/s] (datasheet): 98, 98, 100, 130, 140, 180, 180 -> URDF velocity.
JOINT_SPEEDS_DEG_S = (98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0)
# Link inertials, link_0 .. link_7 (LBR-Stack, see above): mass [kg]; centre of mass in the link
# frame [m]; inertia about the centre of mass in link-frame axes (ixx, ixy, ixz, iyy, iyz, izz)
# [kg m^2]. The masses sum to 23.9 kg, the datasheet's weight.
LINK_MASSES_KG = (4.855658, 3.394011, 4.031991, 3.394011, 4.031989, 1.529239, 2.403626, 0.259474)
LINK_COMS_M = (
    (-0.012857, 0.0, 0.069964),
    (0.0, -0.034819, 0.123299),
    (0.0, 0.039793, 0.086944),
    (0.0, 0.034819, 0.123299),
    (0.0, -0.039793, 0.086944),
    (0.0, -0.029824, 0.076267),
    (0.0, 0.07102, 0.00495),
    (3.0e-06, -2.0e-06, 0.013782),
)
LINK_INERTIAS_KG_M2 = (
    (0.017839, 0.0, 0.000781, 0.022294, 0.0, 0.021334),
    (0.021383, 0.0, 0.0, 0.020403, 0.003797, 0.007563),
    (0.031697, 0.0, 0.0, 0.03008, 0.005889, 0.009666),
    (0.021383, 0.0, 0.0, 0.020403, -0.003797, 0.007563),
    (0.031695, 0.0, 0.0, 0.030079, -0.005889, 0.009665),
    (0.008485, 0.0, 0.0, 0.007136, 0.002806, 0.003848),
    (0.007067, 0.0, 0.0, 0.006804, 0.000311, 0.004629),
    (0.000171, 0.0, 0.0, 0.000171, 0.0, 0.000299),
)
LINK_RADIUS_M = 0.065  # radius of the visual cylinders [m]; ours

# --- Tool -------------------------------------------------------------------------------------
TCP_OFFSET_M = 0.10  # vacuum-tool TCP beyond the flange, along flange z [m]; ours

# --- Default mounts and holding pose ----------------------------------------------------------
# Both arms stand upright on the deck, 0.30 m forward of the platform centre, 0.25 m left/right.
# In the holding pose (see hold_pose) the TCPs are at (0.75, +-0.50, 1.00) m in base_link:
# 1.00 m apart, 0.15 m in front of the platform's front edge, tool z pointing down (vacuum cups
# on top of a 2 m horizontal part carried at 1.0 m), tool x pointing backward (base_R_tcp =
# Ry(pi)).
DEFAULT_MOUNTS: dict[str, tuple[float, float, float, float, float, float]] = {
    "left": (0.30, 0.25, 0.50, 0.0, 0.0, 0.0),
    "right": (0.30, -0.25, 0.50, 0.0, 0.0, 0.0),
}
DEFAULT_HOLD_TCP_M: dict[str, tuple[float, float, float]] = {
    "left": (0.75, 0.50, 1.00),
    "right": (0.75, -0.50, 1.00),
}

Mount = tuple[float, float, float, float, float, float]


def _f(x: float) -> str:
    s = f"{x:.9g}"
    return "0" if s in ("-0", "0") else s


def _xyz(v: tuple[float, ...]) -> str:
    return " ".join(_f(x) for x in v)


def _link_lengths() -> list[float]:
    zs = (0.0,) + JOINT_Z_M + (FLANGE_Z_M,)
    return [zs[i + 1] - zs[i] for i in range(8)]


def _frame_y_offsets() -> list[float]:
    """y of each link frame, link_0 .. link_7, off the arm's axis [m] (visuals sit on the axis)."""
    out, y = [0.0], 0.0
    for o in JOINT_ORIGINS_M:
        y += o[1]
        out.append(round(y, 9))
    return out


def _arm(prefix: str, mount: Mount) -> str:
    x, y, z, roll, pitch, yaw = mount
    lengths = _link_lengths()
    y_off = _frame_y_offsets()
    out = [
        f"  <!-- ===== {prefix} arm: LBR iiwa 7 R800 ===== -->",
        f'  <joint name="{prefix}_mount" type="fixed">',
        f'    <origin xyz="{_xyz((x, y, z))}" rpy="{_xyz((roll, pitch, yaw))}"/>',
        '    <parent link="base_link"/>',
        f'    <child link="{prefix}_link_0"/>',
        "  </joint>",
    ]
    for i in range(8):
        ixx, ixy, ixz, iyy, iyz, izz = LINK_INERTIAS_KG_M2[i]
        out += [
            f'  <link name="{prefix}_link_{i}">',
            "    <inertial>",
            f'      <origin xyz="{_xyz(LINK_COMS_M[i])}" rpy="0 0 0"/>',
            f'      <mass value="{_f(LINK_MASSES_KG[i])}"/>',
            f'      <inertia ixx="{_f(ixx)}" ixy="{_f(ixy)}" ixz="{_f(ixz)}" iyy="{_f(iyy)}" iyz="{_f(iyz)}" '
            f'izz="{_f(izz)}"/>',
            "    </inertial>",
            "    <visual>",
            f'      <origin xyz="{_xyz((0.0, -y_off[i], lengths[i] / 2))}" rpy="0 0 0"/>',
            f'      <geometry><cylinder radius="{_f(LINK_RADIUS_M)}" length="{_f(lengths[i])}"/></geometry>',
            "    </visual>",
            "  </link>",
        ]
    for j in range(7):
        lim = math.radians(JOINT_LIMITS_DEG[j])
        out += [
            f'  <joint name="{prefix}_joint_a{j + 1}" type="revolute">',
            f'    <origin xyz="{_xyz(JOINT_ORIGINS_M[j])}" rpy="0 0 0"/>',
            f'    <parent link="{prefix}_link_{j}"/>',
            f'    <child link="{prefix}_link_{j + 1}"/>',
            f'    <axis xyz="{_xyz(JOINT_AXES[j])}"/>',
            f'    <limit lower="{_f(-lim)}" upper="{_f(lim)}" effort="{_f(JOINT_TORQUES_NM[j])}" '
            f'velocity="{_f(math.radians(JOINT_SPEEDS_DEG_S[j]))}"/>',
            "  </joint>",
        ]
    out += [
        f'  <joint name="{prefix}_flange_joint" type="fixed">',
        f'    <origin xyz="{_xyz(FLANGE_ORIGIN_M)}" rpy="0 0 0"/>',
        f'    <parent link="{prefix}_link_7"/>',
        f'    <child link="{prefix}_flange"/>',
        "  </joint>",
        f'  <link name="{prefix}_flange"/>',
        f'  <joint name="{prefix}_tcp_joint" type="fixed">',
        f'    <origin xyz="0 0 {_f(TCP_OFFSET_M)}" rpy="0 0 0"/>',
        f'    <parent link="{prefix}_flange"/>',
        f'    <child link="{prefix}_tcp"/>',
        "  </joint>",
        f'  <link name="{prefix}_tcp"/>',
    ]
    return "\n".join(out)


HEADER = """<?xml version="1.0"?>
<!-- GENERATED by tools/gen_urdf.py - edit the parameters there, not this file.

  comanip_robot: Mecanum platform (base_link) + two KUKA LBR iiwa 7 R800 arms (left_, right_)
  with flange frames (<arm>_flange) and vacuum-tool TCP frames (<arm>_tcp).

  Sources of the figures:
  - Arm kinematics: KUKA LBR iiwa 7 R800 spec sheet / public datasheet figures: axis heights
    above the arm base in the stretched pose A2 0.340 m, A4 0.740 m, A6 1.140 m, flange 1.266 m.
  - Link frames (heights of the coaxial axes A1/A3/A5/A7 0.1475/0.5475/0.9475/1.231 m, the
    y offsets of the link_2/4/6 frames) and link inertials (mass, centre of mass, inertia):
    LBR-Stack lbr_description, iiwa7_description.xacro (Apache-2.0, CAD-based); 23.9 kg in all.
  - Joint limits (range of motion, datasheet): A1..A7 +-170/120/170/120/170/120/175 deg.
  - Effort (max. torque, datasheet): A1..A7 176/176/110/110/110/40/40 Nm.
  - Velocity (max. axis speed, datasheet): A1..A7 98/98/100/130/140/180/180 deg/s.
  - Arm gravity on a real arm: calibrate it (iiwa-comanip calibrate-arm, config/arms/).
  - TCP: {tcp} m beyond the flange along flange z (our vacuum tool). Tool masses are NOT here:
    they are calibrated and live in config/tools/.
  - Platform: 1.2 m x 0.8 m, deck at 0.5 m; base_link on the floor under its centre (ours).
  Mounts (x y z roll pitch yaw of <arm>_link_0 in base_link): {mounts}
-->
"""


def urdf_text(mounts: dict[str, Mount] | None = None) -> str:
    """The URDF for the given arm mounts (``"left"``/``"right"`` -> x, y, z [m], r, p, y [rad])."""
    m = dict(DEFAULT_MOUNTS)
    if mounts:
        for arm, pose in mounts.items():
            if arm not in m:
                raise ValueError(f"unknown arm {arm!r} in mounts; allowed: {sorted(m)}")
            if len(pose) != 6:
                raise ValueError(f"mount of {arm!r} must have 6 values (x y z roll pitch yaw), got {len(pose)}")
            m[arm] = tuple(float(v) for v in pose)  # type: ignore[assignment]
    lx, ly, lz = PLATFORM_SIZE_M
    mass = PLATFORM_MASS_KG
    ixx = mass * (ly * ly + lz * lz) / 12.0
    iyy = mass * (lx * lx + lz * lz) / 12.0
    izz = mass * (lx * lx + ly * ly) / 12.0
    mounts_txt = "; ".join(f"{a} ({_xyz(p)})" for a, p in m.items())
    parts = [
        HEADER.format(tcp=_f(TCP_OFFSET_M), mounts=mounts_txt),
        '<robot name="comanip_robot">',
        '  <link name="base_link">',
        "    <inertial>",
        f'      <origin xyz="0 0 {_f(lz / 2)}" rpy="0 0 0"/>',
        f'      <mass value="{_f(mass)}"/>',
        f'      <inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>',
        "    </inertial>",
        "    <visual>",
        f'      <origin xyz="0 0 {_f(lz / 2)}" rpy="0 0 0"/>',
        f'      <geometry><box size="{_xyz((lx, ly, lz))}"/></geometry>',
        "    </visual>",
        "  </link>",
        _arm("left", m["left"]),
        _arm("right", m["right"]),
        "</robot>",
        "",
    ]
    return "\n".join(parts)


def hold_pose(mount: Mount, tcp_m: tuple[float, float, float]) -> tuple[float, ...]:
    """Closed-form joint angles A1..A7 [rad] putting the TCP at ``tcp_m`` (base_link) with the
    tool z axis down and tool x backward (base_R_tcp = Ry(pi)).

    Only for an upright mount (roll = pitch = 0). A3 = A5 = 0, so A2/A4/A6 form a planar 3R chain
    in the vertical plane turned by A1; elbow up.
    """
    x0, y0, z0, roll, pitch, yaw = mount
    if abs(roll) > 1e-12 or abs(pitch) > 1e-12:
        raise ValueError("hold_pose: closed form needs an upright mount (roll = pitch = 0)")
    dx, dy = tcp_m[0] - x0, tcp_m[1] - y0
    c, s = math.cos(-yaw), math.sin(-yaw)
    dx, dy = c * dx - s * dy, s * dx + c * dy  # into the arm base frame
    phi = math.atan2(dy, dx)
    reach = math.hypot(dx, dy)
    # wrist centre (on A6) is above the TCP by the flange-to-A6 distance plus the tool offset
    wz = tcp_m[2] - z0 + (FLANGE_Z_M - A6_Z_M) + TCP_OFFSET_M - A2_Z_M
    upper, fore = A4_Z_M - A2_Z_M, A6_Z_M - A4_Z_M
    d = math.hypot(reach, wz)
    if d > upper + fore:
        raise ValueError(f"hold_pose: target out of reach ({d:.3f} m > {upper + fore:.3f} m)")
    beta = math.atan2(reach, wz)  # shoulder-to-wrist direction from vertical
    gamma = math.acos((upper * upper + d * d - fore * fore) / (2 * upper * d))
    a_upper = beta - gamma  # upper-arm angle from vertical (elbow up)
    a_fore = math.atan2(reach - upper * math.sin(a_upper), wz - upper * math.cos(a_upper))
    q2 = a_upper
    q4 = q2 - a_fore  # A4 axis is -y
    q6 = math.pi - a_fore  # wrist link points straight down
    # base_R_flange = Rz(yaw) Rz(phi) Ry(pi) Rz(q7) = Rz(yaw + phi - q7) Ry(pi): q7 = phi + yaw
    q7 = math.atan2(math.sin(phi + yaw), math.cos(phi + yaw))
    return (phi, q2, 0.0, q4, 0.0, q6, q7)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for arm in ("left", "right"):
        ap.add_argument(f"--{arm}", nargs=6, type=float, metavar=("X", "Y", "Z", "R", "P", "YAW"),
                        default=DEFAULT_MOUNTS[arm], help=f"mount of the {arm} arm base in base_link [m, rad]")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "urdf" / "comanip_robot.urdf")
    ap.add_argument("--print-hold", action="store_true", help="print the closed-form holding pose per arm")
    args = ap.parse_args(argv)
    mounts: dict[str, Mount] = {arm: (a[0], a[1], a[2], a[3], a[4], a[5])
                                for arm, a in (("left", args.left), ("right", args.right))}
    args.out.write_text(urdf_text(mounts))
    print(f"wrote {args.out}")
    if args.print_hold:
        for arm in ("left", "right"):
            q = hold_pose(mounts[arm], DEFAULT_HOLD_TCP_M[arm])
            print(f"{arm}: hold_q = ({', '.join(f'{v:.6f}' for v in q)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
