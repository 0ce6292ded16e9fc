"""The BlueROV2 Heavy as MJCF: its body, visual and collision geoms, sites and default classes.

Frames: body origin at the centre of gravity, x forward, y left, z up (m). The inertial
carries the rigid-body mass and inertia of :class:`~diverfollow.world.auv_params.AUVParams`
only; added mass, damping and buoyancy are applied by
:class:`~diverfollow.world.auv.Hydrodynamics`. Dimensions in
``diverfollow/models/auv/README.md``.
"""

from __future__ import annotations

import numpy as np

from diverfollow.world.auv_params import AUVParams
from diverfollow.world.thrusters import THRUSTER_DIRECTIONS, THRUSTER_POSITIONS_M

__all__ = ["CAMERA_MOUNT_FRONT_X", "auv_body_xml", "auv_default_classes_xml"]

#: Body-frame x (m) of the front face of the camera housing. A camera placed at x above
#: this, looking along +x, sees none of the vehicle.
CAMERA_MOUNT_FRONT_X = 0.22

#: T200 thruster body: radius and half-length (m), Blue Robotics T200 drawing (⌀100 × 113 mm).
_T200_RADIUS = 0.05
_T200_HALF_LENGTH = 0.0565


def _vec(values: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def auv_default_classes_xml() -> str:
    """The ``auv_visual`` and ``auv_collision`` default classes, to go inside ``<default>``.

    ``auv_visual``: geoms that never collide (contype = conaffinity = 0), group 1; its
    sites are in group 5, which MuJoCo does not draw by default, so they stay out of
    camera images. ``auv_collision``: a box that collides (contype = conaffinity = 1),
    group 3 (not drawn by default) and fully transparent.
    """
    return (
        '<default class="auv_visual">'
        '<geom contype="0" conaffinity="0" group="1"/>'
        '<site group="5" size="0.01" rgba="1 0.2 0.2 1"/>'
        "</default>"
        '<default class="auv_collision">'
        '<geom type="box" contype="1" conaffinity="1" group="3" rgba="0 0 0 0"/>'
        "</default>"
    )


def auv_body_xml(params: AUVParams, camera_xml: str = "", visuals: bool = True) -> str:
    """The AUV as an MJCF ``<body name="auv" pos="0 0 0">`` element string.

    It holds the free joint ``auv_root``, an ``<inertial>`` at the body origin (the CG)
    carrying the rigid-body mass and inertia only (added mass is applied by
    :class:`~diverfollow.world.auv.Hydrodynamics`), visual geoms in class ``auv_visual`` (colours only: frame,
    hull, eight thrusters, a dark camera housing whose front face is at
    :data:`CAMERA_MOUNT_FRONT_X`), one collision box ``auv_collision_hull`` in class
    ``auv_collision`` of half sizes ``params.hull_half_extents``, and the sites ``auv_cg``,
    ``auv_cb`` and ``thruster_0`` … ``thruster_7`` (each site's z-axis is its thrust
    direction). ``camera_xml`` is inserted verbatim inside the body, in body coordinates
    (m). The enclosing model must use the classes of :func:`auv_default_classes_xml` and
    leave ``compiler/inertiafromgeom`` at "auto" or "false", so the inertial is used.
    With ``visuals=False`` only the joint, the inertial and the collision box remain: the
    dynamics twin that a world steps (every geom and site costs time in each physics step).
    """
    thrusters = "".join(
        f'<geom name="auv_thruster_{i}" type="cylinder" size="{_T200_RADIUS:g} {_T200_HALF_LENGTH:g}" '
        f'pos="{_vec(p)}" zaxis="{_vec(d)}" rgba="0.12 0.12 0.14 1"/>'
        for i, (p, d) in enumerate(zip(THRUSTER_POSITIONS_M, THRUSTER_DIRECTIONS, strict=True))
    )
    thruster_sites = "".join(
        f'<site name="thruster_{i}" pos="{_vec(p)}" zaxis="{_vec(d)}"/>'
        for i, (p, d) in enumerate(zip(THRUSTER_POSITIONS_M, THRUSTER_DIRECTIONS, strict=True))
    )
    housing_half_length = 0.04
    if not visuals:
        return (
            '<body name="auv" pos="0 0 0" childclass="auv_visual"><freejoint name="auv_root"/>'
            f'<inertial pos="0 0 0" mass="{params.mass:.9g}" diaginertia="{_vec(params.inertia)}"/>'
            f'<geom name="auv_collision_hull" class="auv_collision" size="{_vec(params.hull_half_extents)}"/>'
            "</body>"
        )
    return (
        '<body name="auv" pos="0 0 0" childclass="auv_visual">'
        '<freejoint name="auv_root"/>'
        f'<inertial pos="0 0 0" mass="{params.mass:.9g}" diaginertia="{_vec(params.inertia)}"/>'
        # Frame: the two side panels.
        '<geom name="auv_frame_left" type="box" size="0.22 0.006 0.115" pos="0 0.16 0" rgba="0.08 0.08 0.09 1"/>'
        '<geom name="auv_frame_right" type="box" size="0.22 0.006 0.115" pos="0 -0.16 0" rgba="0.08 0.08 0.09 1"/>'
        # Hull: the 4" electronics tube and the buoyancy foam on top.
        '<geom name="auv_hull" type="cylinder" size="0.057 0.14" pos="0 0 0" zaxis="1 0 0" rgba="0.75 0.78 0.8 1"/>'
        '<geom name="auv_buoyancy_foam" type="box" size="0.2 0.15 0.03" pos="0 0 0.095" rgba="0.1 0.3 0.8 1"/>'
        f'<geom name="auv_camera_housing" type="cylinder" size="0.045 {housing_half_length:g}" '
        f'pos="{CAMERA_MOUNT_FRONT_X - housing_half_length:g} 0 0" zaxis="1 0 0" rgba="0.05 0.05 0.06 1"/>'
        f"{thrusters}"
        f'<geom name="auv_collision_hull" class="auv_collision" size="{_vec(params.hull_half_extents)}"/>'
        '<site name="auv_cg" pos="0 0 0"/>'
        f'<site name="auv_cb" pos="{_vec(params.center_of_buoyancy)}"/>'
        f"{thruster_sites}"
        f"{camera_xml}"
        "</body>"
    )
