"""Scene pieces for the level 2–4 tasks: novel shapes and novel articulated objects, plus the
press-order recorder. Built on `SimCell`'s public API, like `objects.py` (which they reuse).

Shapes (one rigid body each): `add_star` (five arms round a hub), `add_toy_car` (body, cabin,
four wheels). Articulated: `add_chest` (a low chest of two drawers side by side),
`add_swivel_box` (an open box whose lid swings about a vertical pin under its knob),
`add_shutter_cabinet` (a cabinet closed by a shutter that slides up). Every handle is graspable
by the RG6 pointing down: its long side points away from the surface it sits on, so the open
fingers straddle it without touching that surface.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable, Sequence

from gondola_rt.sim.tasks.objects import Placer, PlacementError, yaw_quat
from gondola_rt.sim.world import ArticulatedLink, Part

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

Color = Sequence[float]
HANDLE_COLOR = (0.12, 0.12, 0.12, 1.0)
WALL = 0.01


def _z(cell: "SimCell", position: Sequence[float]) -> float:
    return float(position[2]) if len(position) > 2 else cell.cell.table_height


def _shade(color: Color, k: float) -> tuple[float, float, float, float]:
    return tuple(min(1.0, c * k) for c in color[:3]) + (1.0,)  # type: ignore[return-value]


# --- placement ------------------------------------------------------------------------------------


def layout(rng: Any, place_all: Callable[[Placer], Any], attempts: int = 50, **placer: Any) -> tuple[Placer, Any]:
    """Runs `place_all(placer)` on fresh placers (same rng, so seeded) until it finds room for
    everything; returns the placer (for optional distractors after) and what `place_all` returned."""
    err: PlacementError | None = None
    for _ in range(attempts):
        place = Placer(rng, **placer)
        try:
            return place, place_all(place)
        except PlacementError as e:
            err = e
    raise PlacementError(f"no layout found in {attempts} attempts; last: {err}")


# --- novel rigid shapes --------------------------------------------------------------------------


def add_star(cell: "SimCell", name: str, position: Sequence[float], color: Color, radius: float = 0.038,
             height: float = 0.035, yaw: float = 0.0, mass: float = 0.06) -> int:
    """A five-pointed star standing on the table: a hub cylinder and five box arms, `radius` from
    the centre to a tip; the body frame is at its centre, `height / 2` above the table."""
    hub = 0.4 * radius
    arm = radius - 0.5 * hub
    parts = [Part("cylinder", (hub, height), color=color)]
    for k in range(5):
        a = 2 * math.pi * k / 5
        r = hub * 0.5 + arm / 2
        parts.append(Part("box", (arm, 0.45 * hub + 0.006, height), (r * math.cos(a), r * math.sin(a), 0.0),
                          yaw_quat(a), color=color))
    x, y = position[0], position[1]
    return cell.add_compound(name, parts, (x, y, _z(cell, position) + height / 2), yaw_quat(yaw), mass=mass,
                             kind="star", radius=radius, height=height)


def add_toy_car(cell: "SimCell", name: str, position: Sequence[float], color: Color, yaw: float = 0.0,
                mass: float = 0.08) -> int:
    """A toy car 8 cm long: a body over four wheels and a cabin on top; origin at its bottom
    centre (the wheels' lowest points) on the table."""
    wheel_r, wheel_w = 0.011, 0.01
    body = (0.08, 0.04, 0.02)
    bz = 2 * wheel_r - 0.004 + body[2] / 2  # body centre height above the wheels' bottom
    wheel_orn = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))  # cylinder axis along y
    parts = [
        Part("box", body, (0, 0, bz), color=color),
        Part("box", (0.04, 0.036, 0.02), (-0.006, 0, bz + body[2] / 2 + 0.01), color=_shade(color, 0.75)),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):
            at = (sx * 0.026, sy * (body[1] / 2 + wheel_w / 2 - 0.002), wheel_r)
            parts.append(Part("cylinder", (wheel_r, wheel_w), at, wheel_orn, color=(0.08, 0.08, 0.08, 1.0)))
    x, y = position[0], position[1]
    return cell.add_compound(name, parts, (x, y, _z(cell, position) + 0.0005), yaw_quat(yaw), mass=mass,
                             kind="toy_car", length=body[0])


# --- novel articulated objects ------------------------------------------------------------------------


def _box_walls(sx: float, sy: float, sz: float, color: Color, top: bool, front: bool) -> list[Part]:
    """Floor, two sides, back (+x) and optionally a top and a front (-x) of a box of full size."""
    t = WALL
    parts = [
        Part("box", (sx, sy, t), (0, 0, t / 2), color=color),
        Part("box", (sx, t, sz - t), (0, sy / 2 - t / 2, (sz + t) / 2), color=color),
        Part("box", (sx, t, sz - t), (0, -sy / 2 + t / 2, (sz + t) / 2), color=color),
        Part("box", (t, sy - 2 * t, sz - t), (sx / 2 - t / 2, 0, (sz + t) / 2), color=color),
    ]
    if top:
        parts.append(Part("box", (sx, sy, t), (0, 0, sz - t / 2), color=color))
    if front:
        parts.append(Part("box", (t, sy - 2 * t, sz - t), (-sx / 2 + t / 2, 0, (sz + t) / 2), color=color))
    return parts


def _drawer_parts(dx: float, dy: float, dz: float, color: Color) -> list[Part]:
    """An open-top tray centred on its link frame; its front panel (-x) a shade darker."""
    t = WALL
    return [
        Part("box", (dx, dy, t), (0, 0, -dz / 2 + t / 2), color=color),
        Part("box", (dx, t, dz), (0, dy / 2 - t / 2, 0), color=color),
        Part("box", (dx, t, dz), (0, -dy / 2 + t / 2, 0), color=color),
        Part("box", (t, dy, dz), (dx / 2 - t / 2, 0, 0), color=color),
        Part("box", (t, dy, dz), (-dx / 2 + t / 2, 0, 0), color=_shade(color, 0.85)),
    ]


def add_chest(
    cell: "SimCell", name: str, position: Sequence[float], yaw: float = 0.0,
    size: Sequence[float] = (0.24, 0.46, 0.11), travel: float = 0.18, color: Color = (0.35, 0.45, 0.55, 1.0),
    handle: Sequence[float] = (0.07, 0.022, 0.026), friction: float = 1.5,
) -> int:
    """A low chest of two drawers side by side (links `left_drawer` at +y, `right_drawer` at -y)
    sliding out along the chest's -x (towards the robot when `yaw` points the chest's +x away from
    it) up to `travel`, each with a pull handle (`left_handle`, `right_handle`) sticking out
    `handle[0]` from the middle of its front. `chest_bay_offset(size)` is a drawer's centre line
    from the chest's."""
    sx, sy, sz = size
    t = WALL
    base = _box_walls(sx, sy, sz, color, top=True, front=False)
    base.append(Part("box", (sx - t, t, sz - 2 * t), (-t / 2, 0, sz / 2), color=color))  # divider
    bay = (sy - 3 * t) / 2
    dx, dy, dz = sx - t - 0.004, bay - 0.004, sz - 2 * t - 0.006
    hx, hy, hz = handle
    links: list[ArticulatedLink] = []
    for which, side in (("left", 1.0), ("right", -1.0)):
        links.append(ArticulatedLink(
            f"{which}_drawer", _drawer_parts(dx, dy, dz, color), joint="prismatic", axis=(-1, 0, 0),
            position=(-sx / 2 + dx / 2, side * chest_bay_offset(size), sz / 2), limits=(0.0, travel), mass=0.3,
            friction=friction))
        links.append(ArticulatedLink(
            f"{which}_handle", [Part("box", (hx, hy, hz), color=HANDLE_COLOR)], parent=f"{which}_drawer",
            position=(-dx / 2 - hx / 2, 0.0, 0.0), mass=0.05))
    x, y = position[0], position[1]
    return cell.add_articulated(name, base, links, (x, y, _z(cell, position)), yaw_quat(yaw), kind="chest",
                                travel=travel)


def chest_bay_offset(size: Sequence[float]) -> float:
    """Lateral offset of each drawer's centre line from the chest's (`add_chest`)."""
    return WALL / 2 + (float(size[1]) - 3 * WALL) / 4


def add_swivel_box(
    cell: "SimCell", name: str, position: Sequence[float], yaw: float = 0.0,
    size: Sequence[float] = (0.16, 0.16, 0.07), color: Color = (0.6, 0.3, 0.2, 1.0),
    lid_color: Color | None = None, inset: float = 0.03, knob: Sequence[float] = (0.055, 0.02, 0.04),
    max_angle: float = 1.9, friction: float = 0.05,
) -> int:
    """An open box with a swivel lid (link `lid`): the lid turns about a vertical pin `inset` from
    its (-x, -y) corner, under a knob (link `knob`, a bar on the lid). Turning the knob
    counter-clockwise (seen from above) by up to `max_angle` swings the lid off the box."""
    sx, sy, sz = size
    t = WALL
    base = _box_walls(sx, sy, sz, color, top=False, front=True)
    lc = lid_color or _shade(color, 1.25)
    pin = (-sx / 2 + inset, -sy / 2 + inset, sz + 0.001)  # 1 mm above the walls: it swings freely
    lid = Part("box", (sx, sy, t), (sx / 2 - inset, sy / 2 - inset, t / 2), color=lc)
    kx, ky, kz = knob
    links = [
        ArticulatedLink("lid", [lid], joint="revolute", axis=(0, 0, 1), position=pin, limits=(0.0, max_angle),
                        mass=0.08, friction=friction),
        ArticulatedLink("knob", [Part("box", (kx, ky, kz), color=HANDLE_COLOR)], parent="lid",
                        position=(0.0, 0.0, t + kz / 2), mass=0.01),
    ]
    x, y = position[0], position[1]
    return cell.add_articulated(name, base, links, (x, y, _z(cell, position)), yaw_quat(yaw), kind="swivel_box",
                                max_angle=max_angle, inset=inset)


def add_shutter_cabinet(
    cell: "SimCell", name: str, position: Sequence[float], yaw: float = 0.0,
    size: Sequence[float] = (0.22, 0.28, 0.12), travel: float = 0.14, color: Color = (0.5, 0.55, 0.3, 1.0),
    shutter_color: Color | None = None, handle: Sequence[float] = (0.06, 0.022, 0.026),
    handle_z: float = 0.03, friction: float = 3.0, mass: float = 0.15,
) -> int:
    """A cabinet whose open front (-x) is closed by a shutter (link `shutter`) that slides up (+z)
    by up to `travel`, with a pull handle (link `handle`) sticking out `handle[0]` from its front,
    `handle_z` above its middle (high up, the cameras behind the cabinet see it over the top).
    The shutter's joint friction (N) exceeds its weight: it stays where it is let go."""
    sx, sy, sz = size
    t = WALL
    base = _box_walls(sx, sy, sz, color, top=True, front=False)
    sc = shutter_color or _shade(color, 0.8)
    hx, hy, hz = handle
    links = [
        ArticulatedLink("shutter", [Part("box", (t, sy, sz - 0.004), color=sc)], joint="prismatic", axis=(0, 0, 1),
                        position=(-sx / 2 - t / 2 - 0.001, 0.0, sz / 2 + 0.002), limits=(0.0, travel), mass=mass,
                        friction=friction),
        ArticulatedLink("handle", [Part("box", (hx, hy, hz), color=HANDLE_COLOR)], parent="shutter",
                        position=(-t / 2 - hx / 2, 0.0, handle_z), mass=0.03),
    ]
    x, y = position[0], position[1]
    return cell.add_articulated(name, base, links, (x, y, _z(cell, position)), yaw_quat(yaw), kind="shutter_cabinet",
                                travel=travel)


def facing_base(xy: Sequence[float]) -> float:
    """The yaw that points an object's +x away from the robot base (its -x front faces the base)."""
    return math.atan2(float(xy[1]), float(xy[0]))


# --- press order -------------------------------------------------------------------------------------


class PressOrder:
    """Records the order in which buttons go down (each press = a rising edge of
    `SimCell.button_pressed`), checked every `every` physics steps by a step hook. The hook
    removes itself when a button it watches has left the scene (the cell was reset)."""

    def __init__(self, cell: "SimCell", names: Sequence[str], every: int = 2) -> None:
        self.cell, self.names, self.every = cell, tuple(names), every
        self._objects = {n: cell.object(n) for n in self.names}
        self.presses: list[str] = []
        self._down = {n: False for n in self.names}
        self._n = 0
        cell.add_step_hook(self._hook)

    def _hook(self) -> None:
        self._n += 1
        if self._n % self.every:
            return
        objects = self.cell.objects
        for n in self.names:
            if objects.get(n) is not self._objects[n]:  # removed (or replaced by a namesake)
                self.cell.remove_step_hook(self._hook)
                return
            down = self.cell.button_pressed(n)
            if down and not self._down[n]:
                self.presses.append(n)
            self._down[n] = down

    def first_presses(self) -> list[str]:
        """Each button once, in the order of its first press."""
        return list(dict.fromkeys(self.presses))
