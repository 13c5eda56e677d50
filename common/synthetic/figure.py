"""The articulated walking figure of the synthetic scene: body parts posed over time.

A figure of height ``H`` is built in *figure space* (metres, floor at y = 0, facing +z,
y up) from capsules (limbs, neck) and ellipsoids (pelvis, torso, head, feet), posed by a
simple periodic gait (hips, knees, shoulders, elbows, foot pitch), lifted so its lowest
point touches the floor, then placed in the world by a similarity transform (heading about
world y, uniform scale, translation) that walks it around an ellipse inside the bounding
box. Each part carries its own rigid frame so the solid texture can be evaluated in body
coordinates and moves with the limb.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: part id -> name; ``SynthView.part_id`` indexes this tuple (-1 = background)
PART_NAMES: tuple[str, ...] = (
    "pelvis", "torso", "neck", "head",
    "upper_arm_l", "forearm_l", "hand_l", "upper_arm_r", "forearm_r", "hand_r",
    "thigh_l", "shin_l", "foot_l", "thigh_r", "shin_r", "foot_r",
)
_PID = {name: i for i, name in enumerate(PART_NAMES)}

Material = Literal["skin", "shirt", "trousers", "shoes"]

#: gait cycles per second (one cycle = two steps)
GAIT_HZ = 0.9
#: walking speed in figure heights per second
WALK_SPEED_H_PER_S = 0.45


@dataclass(frozen=True)
class BodyPart:
    """One posed primitive in world coordinates.

    ``kind`` is 'capsule' (segment ``a_m``-``b_m``, ``radius_m``) or 'ellipsoid'
    (``centre_m``, local ``axes`` as columns, semi-axes ``radii_m``). ``origin_m`` and
    ``frame`` (columns = local axes) define the body coordinates the texture is evaluated
    in: ``local = frame.T @ (p - origin_m) / texture_scale``.
    """

    part_id: int
    kind: Literal["capsule", "ellipsoid"]
    material: Material
    origin_m: F64
    frame: F64
    a_m: F64
    b_m: F64
    radius_m: float
    centre_m: F64
    axes: F64
    radii_m: F64
    texture_scale: float = 1.0

    @property
    def name(self) -> str:
        return PART_NAMES[self.part_id]

    def bounding_sphere(self) -> tuple[F64, float]:
        """(centre, radius) of a sphere containing the part."""
        if self.kind == "capsule":
            c = 0.5 * (self.a_m + self.b_m)
            return c, float(0.5 * np.linalg.norm(self.b_m - self.a_m) + self.radius_m)
        return self.centre_m, float(np.max(self.radii_m))

    def lowest_y(self) -> float:
        """Lowest world y of the part's surface."""
        if self.kind == "capsule":
            return float(min(self.a_m[1], self.b_m[1]) - self.radius_m)
        return float(self.centre_m[1] - np.linalg.norm(self.axes[1, :] * self.radii_m))

    def support(self, direction: F64) -> float:
        """max over surface points p of ``p . direction`` (direction unit length)."""
        if self.kind == "capsule":
            return float(max(self.a_m @ direction, self.b_m @ direction) + self.radius_m)
        return float(self.centre_m @ direction
                     + np.linalg.norm((direction @ self.axes) * self.radii_m))

    def transformed(self, rot: F64, scale: float, shift_m: F64,
                    texture_follows_scale: bool = True) -> BodyPart:
        """The part under ``p -> scale * rot @ p + shift_m``."""
        def pt(p: F64) -> F64:
            return scale * (rot @ p) + shift_m
        return replace(self, origin_m=pt(self.origin_m), frame=rot @ self.frame,
                       a_m=pt(self.a_m), b_m=pt(self.b_m), radius_m=self.radius_m * scale,
                       centre_m=pt(self.centre_m), axes=rot @ self.axes,
                       radii_m=self.radii_m * scale,
                       texture_scale=self.texture_scale * (scale if texture_follows_scale
                                                           else 1.0))


def rot_x(angle: float) -> F64:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle: float) -> F64:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _bone_frame(down: F64) -> F64:
    """Frame whose y axis points up the bone (against ``down``), x close to figure x."""
    y = -down / np.linalg.norm(down)
    x = np.array([1.0, 0.0, 0.0]) - y[0] * y
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _limb_dir(swing: float, abduct: float, side: float) -> F64:
    """Unit vector down a limb swung forward by ``swing`` and outward by ``abduct`` (rad)."""
    return np.array([side * np.sin(abduct), -np.cos(abduct) * np.cos(swing),
                     np.cos(abduct) * np.sin(swing)])


def capsule(name: str, material: Material, a: F64, b: F64, r: float) -> BodyPart:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    frame = _bone_frame(b - a) if np.linalg.norm(b - a) > 1e-9 else np.eye(3)
    return BodyPart(part_id=_PID[name], kind="capsule", material=material, origin_m=a,
                    frame=frame, a_m=a, b_m=b, radius_m=float(r), centre_m=0.5 * (a + b),
                    axes=frame, radii_m=np.full(3, float(r)))


def ellipsoid(name: str, material: Material, centre: F64, axes: F64,
              radii: tuple[float, float, float]) -> BodyPart:
    c = np.asarray(centre, dtype=np.float64)
    return BodyPart(part_id=_PID[name], kind="ellipsoid", material=material, origin_m=c,
                    frame=axes, a_m=c, b_m=c, radius_m=float(max(radii)), centre_m=c,
                    axes=axes, radii_m=np.asarray(radii, dtype=np.float64))


def pose_figure(time_s: float, height_m: float, limb_scale: float = 1.0) -> list[BodyPart]:
    """The figure in figure space at ``time_s``: feet on y = 0, facing +z.

    ``limb_scale`` multiplies the radii of arms, legs and neck (thin-limb hard case).
    """
    H = height_m
    ph = 2.0 * np.pi * GAIT_HZ * time_s
    parts: list[BodyPart] = [
        ellipsoid("pelvis", "trousers", [0, 0.55 * H, 0], np.eye(3),
                  (0.105 * H, 0.075 * H, 0.07 * H)),
        ellipsoid("torso", "shirt", [0, 0.70 * H, 0], rot_y(0.06 * np.sin(ph)),
                  (0.12 * H, 0.165 * H, 0.075 * H)),
        capsule("neck", "skin", [0, 0.83 * H, 0], [0, 0.87 * H, 0], 0.03 * H * limb_scale),
        ellipsoid("head", "skin", [0, 0.925 * H, 0.005 * H], rot_y(0.1 * np.sin(0.5 * ph)),
                  (0.058 * H, 0.072 * H, 0.065 * H)),
    ]
    for side, sfx, sign in ((1.0, "l", 1.0), (-1.0, "r", -1.0)):
        s = np.sin(ph) * sign
        c = np.cos(ph) * sign
        # legs: thigh swings with the gait, the knee flexes while the leg swings forward
        hip = np.array([side * 0.085 * H, 0.53 * H, 0.0])
        thigh_sw = 0.42 * s
        knee_flex = 0.08 + 0.6 * max(0.0, c)
        knee = hip + 0.245 * H * _limb_dir(thigh_sw, 0.02, side)
        shin_sw = thigh_sw - knee_flex
        ankle = knee + 0.245 * H * _limb_dir(shin_sw, 0.0, side)
        parts.append(capsule(f"thigh_{sfx}", "trousers", hip, knee, 0.052 * H * limb_scale))
        parts.append(capsule(f"shin_{sfx}", "trousers", knee, ankle, 0.038 * H * limb_scale))
        foot_rot = rot_x(-0.6 * (shin_sw + 0.1))
        parts.append(ellipsoid(f"foot_{sfx}", "shoes",
                               ankle + foot_rot @ np.array([0, -0.012 * H, 0.035 * H]),
                               foot_rot, (0.032 * H * min(1.0, 2 * limb_scale), 0.022 * H,
                                          0.075 * H)))
        # arms swing against the leg on the same side, elbows bend forward
        shoulder = np.array([side * 0.155 * H, 0.815 * H, 0.0])
        arm_sw = -0.35 * s
        elbow = shoulder + 0.165 * H * _limb_dir(arm_sw, 0.09, side)
        fore_sw = arm_sw + 0.25 + 0.2 * max(0.0, s)
        wrist = elbow + 0.15 * H * _limb_dir(fore_sw, 0.05, side)
        hand = wrist + 0.045 * H * _limb_dir(fore_sw, 0.05, side)
        parts.append(capsule(f"upper_arm_{sfx}", "shirt", shoulder, elbow,
                             0.03 * H * limb_scale))
        parts.append(capsule(f"forearm_{sfx}", "skin", elbow, wrist, 0.024 * H * limb_scale))
        parts.append(capsule(f"hand_{sfx}", "skin", wrist, hand, 0.022 * H * limb_scale))
    lift = -min(p.lowest_y() for p in parts)
    return [p.transformed(np.eye(3), 1.0, np.array([0.0, lift, 0.0])) for p in parts]


@dataclass(frozen=True)
class WalkPath:
    """Where the figure is: an ellipse of semi-axes ``radius_x_m``/``radius_z_m`` on the floor."""

    centre_m: F64          # (x, floor y, z)
    radius_x_m: float
    radius_z_m: float
    height_m: float

    @classmethod
    def inside_box(cls, box_centre_m: F64, box_size_m: F64,
                   height_m: float | None = None) -> WalkPath:
        """The largest path that keeps a figure sized to the box inside it."""
        c = np.asarray(box_centre_m, dtype=np.float64)
        size = np.asarray(box_size_m, dtype=np.float64)
        H = float(min(0.92 * size[1], 1.4 * min(size[0], size[2]))) if height_m is None \
            else float(height_m)
        # half the figure's horizontal reach (arm swing, stride) ~ 0.3 H
        reach = 0.3 * H
        return cls(centre_m=np.array([c[0], c[1] - 0.5 * size[1], c[2]]),
                   radius_x_m=max(0.0, 0.5 * size[0] - reach),
                   radius_z_m=max(0.0, 0.5 * size[2] - reach), height_m=H)

    def placement(self, time_s: float) -> tuple[F64, float]:
        """(root position on the floor, heading about world y in rad) at ``time_s``."""
        speed = WALK_SPEED_H_PER_S * self.height_m
        mean_r = 0.5 * (self.radius_x_m + self.radius_z_m)
        if mean_r < 0.05 * self.height_m:
            # no room to walk: step on the spot and turn
            return self.centre_m.copy(), 0.6 * time_s
        theta = speed / mean_r * time_s
        pos = self.centre_m + np.array([self.radius_x_m * np.cos(theta), 0.0,
                                        self.radius_z_m * np.sin(theta)])
        tangent_x = -self.radius_x_m * np.sin(theta)
        tangent_z = self.radius_z_m * np.cos(theta)
        return pos, float(np.arctan2(tangent_x, tangent_z))

    def posed(self, time_s: float, limb_scale: float = 1.0) -> list[BodyPart]:
        """The figure's parts in world coordinates at ``time_s``."""
        pos, heading = self.placement(time_s)
        rot = rot_y(heading)
        return [p.transformed(rot, 1.0, pos)
                for p in pose_figure(time_s, self.height_m, limb_scale)]
