"""A scripted pick-and-place expert that reads LIBERO's privileged simulator state.

Closed loop on the true poses: hover, descend, close, lift, carry, lower, open, retreat. Position law
``clip(POS_GAIN * err - VEL_GAIN * v, -1, 1)`` (an OSC_POSE delta action behaves like a velocity, 1 ~ 1.25 cm
per step), orientation held at the start pose except a planned yaw about world z. Grasp points and yaws are
chosen from the collision geoms (as oriented boxes) of the object and its neighbours:

* objects narrower than the open hand are grasped across their narrowest horizontal direction at
  ``max(centre, top - 3 cm)`` (the palm then sits just above the top),
* wider objects (bowls) are pinched at the rim with the fingers pre-opened to ~4 cm,

choosing among candidates the one with the most clearance to the other geoms (the hand is ~20 cm wide along
the finger axis). Up to ``max_retries`` regrasps when a lift shows the object did not come along.

Supported goals: ``on`` / ``in`` predicates (solved one after the other) whose first argument is a movable object
and whose target is an object, an object's region (e.g. ``basket_1_contain_region``) or a fixture's or the
table's region. Other goals (open a drawer, turn on the stove, close the microwave, 'in' a fixture's drawer)
raise :class:`UnsupportedTask`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

POS_GAIN = 20.0  # action per metre of position error
VEL_GAIN = 2.0  # action per m/s of eef velocity (damping)
ORI_SCALE = 0.5  # rad per unit orientation action (OSC_POSE output_max)
CONTROL_HZ = 20.0
MAX_OPEN_WIDTH = 0.076  # Panda finger gap, fully open
NARROW_GRASP_MAX = 0.066  # widest object grasped across its body
HAND_HALF_SPAN = 0.104 + 0.032  # hand capsule half length along the finger axis + radius
HAND_BOTTOM = 0.04  # hand capsule bottom above the grip site
FINGER_LEN = 0.055  # fingers extend this far above the grip site (to the hand)


class UnsupportedTask(ValueError):
    """The task's goal is not a single pick-and-place predicate this expert can solve."""


@dataclass(frozen=True)
class PickPlaceGoal:
    relation: str  # "on" | "in"
    obj: str  # movable object name
    target: str  # object name or site name
    target_is_site: bool


def parse_goals(raw_env: Any) -> tuple[PickPlaceGoal, ...]:
    """The task's on/in predicates in order, or UnsupportedTask with the reason."""
    env = raw_env.env if hasattr(raw_env, "env") else raw_env
    goal = env.parsed_problem["goal_state"]
    if not goal:
        raise UnsupportedTask("goal is empty")
    out = []
    for raw in goal:
        pred = [str(p).lower() for p in raw]
        if len(pred) != 3 or pred[0] not in ("on", "in"):
            raise UnsupportedTask(f"goal predicate {raw} is not an 'on'/'in' placement")
        rel, obj, target = pred
        if obj not in env.objects_dict:
            raise UnsupportedTask(f"goal object {obj!r} is not a movable object")
        if target in env.objects_dict:
            out.append(PickPlaceGoal(rel, obj, target, target_is_site=False))
            continue
        if target not in env.object_sites_dict:
            raise UnsupportedTask(f"goal target {target!r} is neither an object nor a known region")
        owner = _site_owner(env, target)
        if rel == "in" and owner in env.fixtures_dict:
            raise UnsupportedTask(
                f"'in' {target!r} of fixture {owner!r} (drawer/microwave) needs opening first"
            )
        out.append(PickPlaceGoal(rel, obj, target, target_is_site=True))
    return tuple(out)


_CLOSED_CONTAINERS = ("cabinet", "microwave", "drawer", "fridge")


def _site_owner(env: Any, site: str) -> str | None:
    for name in list(env.objects_dict) + list(env.fixtures_dict):
        if site.startswith(name + "_"):
            return name
    return None


# ----------------------------------------------------------------------------------------------- geometry
def _descendants(model: Any, root: int) -> set[int]:
    out = {root}
    changed = True
    while changed:
        changed = False
        for b in range(model.nbody):
            if b not in out and int(model.body_parentid[b]) in out:
                out.add(b)
                changed = True
    return out


def collision_geoms(model: Any, root_body: int) -> list[int]:
    bodies = _descendants(model, root_body)
    return [
        g
        for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]


_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def geom_corners(model: Any, data: Any, geoms: list[int]) -> np.ndarray:
    """World corners (8 per geom) of the geoms' local bounding boxes."""
    if not geoms:
        return np.zeros((0, 3))
    pts = []
    for g in geoms:
        c, h = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        local = c + _SIGNS * h
        pts.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    return np.concatenate(pts)


def _rotz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap_half_pi(theta: float) -> float:
    """Finger axis is a line: yaw modulo pi, in [-pi/2, pi/2)."""
    return float((theta + np.pi / 2) % np.pi - np.pi / 2)


def yaw_for_finger_axis(u: np.ndarray) -> float:
    """Yaw about world z that puts the finger axis (world y at yaw 0) along the xy direction u."""
    return _wrap_half_pi(float(np.arctan2(-u[0], u[1])))


def _mat_to_axis_angle(r: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-8:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(v)
    if n < 1e-8:  # angle ~ pi
        w, vecs = np.linalg.eigh((r + r.T) / 2.0)
        axis = vecs[:, int(np.argmax(w))]
        return axis * angle
    return v / n * angle


def _quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class GraspPlan:
    point: np.ndarray  # grip-site target (3,)
    yaw: float
    rim: bool  # pinch a wall with pre-opened fingers
    clearance: float


@dataclass
class ExpertConfig:
    max_retries: int = field(default=2, metadata={"help": "regrasps after a failed lift"})
    hover_height: float = field(default=0.08, metadata={"help": "m above the grasp point before descending"})
    carry_margin: float = field(
        default=0.04, metadata={"help": "m of clearance above obstacles while carrying"}
    )
    release_height: float = field(
        default=0.012, metadata={"help": "m between object bottom and target top at release"}
    )
    rim_preclose_steps: int = field(
        default=4, metadata={"help": "close steps from open to pre-open ~4 cm for rims"}
    )

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError("max_retries: must be >= 0")
        if self.hover_height <= 0 or self.carry_margin < 0 or self.release_height < 0:
            raise ValueError("hover_height/carry_margin/release_height: must be positive")


class PickPlaceExpert:
    """Stateful controller: ``act(raw_obs)`` returns the next 7-dim action for the wrapped LIBERO env."""

    def __init__(self, raw_env: Any, config: ExpertConfig | None = None) -> None:
        self.cfg = config or ExpertConfig()
        self.env = raw_env.env if hasattr(raw_env, "env") else raw_env
        self.goals = parse_goals(raw_env)
        self.goal_index = 0
        self.model = self.env.sim.model
        self.data = self.env.sim.data
        self._obj_geoms = {
            name: collision_geoms(self.model, int(self.env.obj_body_id[name]))
            for name in self.env.objects_dict
        }
        self._fixture_geoms: dict[str, list[int]] = {}
        for name, fx in self.env.fixtures_dict.items():
            try:
                bid = self.model.body(fx.root_body).id
            except Exception:  # noqa: S112  a fixture without its own body (rare); ignore for clearance
                continue
            self._fixture_geoms[name] = collision_geoms(self.model, int(bid))
        self._gripper_geoms = {
            g for g in range(self.model.ngeom) if self.model.geom(g).name.startswith("gripper0_")
        }
        self.phase = "start"
        self.retries = 0
        self.t = 0
        self.phase_t = 0
        self._prev_pos: np.ndarray | None = None
        self._r0: np.ndarray | None = None
        self._plan: GraspPlan | None = None
        self._grip_cmd = -1.0
        self._lift_z0 = 0.0
        self._hold_offset = np.zeros(3)  # object origin - eef, measured after the grasp
        self._bottom_below_eef = 0.0
        self._carry_z = 0.0
        self.finished = False
        self.failure: str | None = None

    @property
    def goal(self) -> PickPlaceGoal:
        return self.goals[self.goal_index]

    # ------------------------------------------------------------------------------------- scene queries
    def _corners(self, name: str) -> np.ndarray:
        return geom_corners(self.model, self.data, self._obj_geoms[name])

    def _obj_pos(self, name: str) -> np.ndarray:
        return np.array(self.data.body_xpos[self.env.obj_body_id[name]], dtype=np.float64)

    def _obstacle_points(self, exclude: set[str]) -> np.ndarray:
        pts = [self._corners(n) for n in self._obj_geoms if n not in exclude]
        pts += [
            geom_corners(self.model, self.data, g) for n, g in self._fixture_geoms.items() if n not in exclude
        ]
        pts = [p for p in pts if len(p)]
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def _target_xy_and_top(self) -> tuple[np.ndarray, float]:
        g = self.goal
        if not g.target_is_site:
            c = self._corners(g.target)
            centre = self._obj_pos(g.target)[:2]
            near = np.linalg.norm(c[:, :2] - centre, axis=1) < 0.03
            top = float(c[near, 2].max()) if near.any() else float(c[:, 2].max())
            return centre, top
        sid = self.model.site(g.target).id
        xy = np.array(self.data.site_xpos[sid][:2], dtype=np.float64)
        z = float(self.data.site_xpos[sid][2])
        if g.relation == "in":
            # Drop so that the object's origin ends inside the region box: aim at its centre height.
            return xy, z - float(self.model.site_size[sid][2]) * 0.5
        return xy, z

    def _object_in_contact_with_scene(self) -> bool:
        own = set(self._obj_geoms[self.goal.obj])
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in own and g2 not in own and g2 not in self._gripper_geoms:
                return True
            if g2 in own and g1 not in own and g1 not in self._gripper_geoms:
                return True
        return False

    # -------------------------------------------------------------------------------------- grasp plan
    def plan_grasp(self) -> GraspPlan:
        corners = self._corners(self.goal.obj)
        top, bottom = float(corners[:, 2].max()), float(corners[:, 2].min())
        centre_z = 0.5 * (top + bottom)
        xy = corners[:, :2]
        obstacles = self._obstacle_points({self.goal.obj})
        # Only obstacles the hand or fingers can hit at the grasp height matter.
        candidates: list[GraspPlan] = []
        widths = []
        for phi in np.deg2rad(np.arange(0.0, 180.0, 7.5)):
            u = np.array([np.cos(phi), np.sin(phi)])
            proj = xy @ u
            widths.append((float(proj.max() - proj.min()), phi))
        min_width = min(w for w, _ in widths)
        if min_width <= NARROW_GRASP_MAX:
            z = max(centre_z, top - 0.03, bottom + 0.012)
            for w, phi in widths:
                if w > NARROW_GRASP_MAX:
                    continue
                u = np.array([np.cos(phi), np.sin(phi)])
                v = np.array([-u[1], u[0]])
                mid_u = 0.5 * ((xy @ u).max() + (xy @ u).min())
                mid_v = 0.5 * ((xy @ v).max() + (xy @ v).min())
                point = np.array([*(mid_u * u + mid_v * v), z])
                clearance = self._clearance(point, u, MAX_OPEN_WIDTH / 2 + 0.012, obstacles)
                # Prefer clearance, then a narrow grip, then little yaw.
                yaw = yaw_for_finger_axis(u)
                candidates.append(GraspPlan(point, yaw, False, clearance - 0.3 * w - 0.01 * abs(yaw)))
        else:
            # Rim pinch: the wall at radius r along direction d, fingers along d.
            centre = self._obj_pos(self.goal.obj)[:2]
            radial = np.linalg.norm(xy - centre, axis=1)
            r = float(np.percentile(radial, 95))
            rim_top_pts = corners[corners[:, 2] > top - 0.01]
            r_rim = (
                float(np.median(np.linalg.norm(rim_top_pts[:, :2] - centre, axis=1)))
                if len(rim_top_pts)
                else r
            )
            z = top - 0.018
            for psi in np.deg2rad(np.arange(0.0, 360.0, 22.5)):
                d = np.array([np.cos(psi), np.sin(psi)])
                point = np.array([*(centre + (r_rim - 0.003) * d), z])
                clearance = self._clearance(point, d, 0.03, obstacles)
                yaw = yaw_for_finger_axis(d)
                # Rims facing the robot (-x) are easiest to reach.
                candidates.append(GraspPlan(point, yaw, True, clearance - 0.01 * abs(yaw) - 0.004 * d[0]))
        best = max(candidates, key=lambda p: p.clearance)
        return best

    def _clearance(
        self, point: np.ndarray, u: np.ndarray, finger_reach: float, obstacles: np.ndarray
    ) -> float:
        """Smallest distance from the open fingers and the hand to obstacle points that reach their height."""
        if len(obstacles) == 0:
            return 1.0
        v = np.array([-u[1], u[0]])
        rel = obstacles[:, :2] - point[:2]
        along, across = np.abs(rel @ u), np.abs(rel @ v)
        dz = obstacles[:, 2] - point[2]
        # Fingers: a slab |along| <= finger_reach, |across| <= 1 cm, from the tips up to the hand.
        finger_pts = dz > -0.01
        d_f = np.hypot(np.maximum(along - finger_reach, 0.0), np.maximum(across - 0.012, 0.0))
        d_f = np.where(finger_pts, d_f, 1.0)
        # Hand: a capsule |along| <= HAND_HALF_SPAN, |across| <= 3.2 cm, from HAND_BOTTOM up.
        hand_pts = dz > HAND_BOTTOM - 0.005
        d_h = np.hypot(np.maximum(along - HAND_HALF_SPAN, 0.0), np.maximum(across - 0.032, 0.0))
        d_h = np.where(hand_pts, d_h, 1.0)
        return float(min(d_f.min(), d_h.min()))

    # --------------------------------------------------------------------------------------- control
    def _move(self, raw_obs: dict[str, Any], target: np.ndarray, yaw: float, grip: float) -> np.ndarray:
        pos = np.asarray(raw_obs["robot0_eef_pos"], dtype=np.float64)
        vel = (pos - self._prev_pos) * CONTROL_HZ if self._prev_pos is not None else np.zeros(3)
        a = np.zeros(7)
        a[:3] = np.clip(POS_GAIN * (target - pos) - VEL_GAIN * vel, -1.0, 1.0)
        r_cur = _quat_xyzw_to_mat(raw_obs["robot0_eef_quat"])
        assert self._r0 is not None  # noqa: S101  set at reset (narrows the type)
        err = _mat_to_axis_angle(_rotz(yaw) @ self._r0 @ r_cur.T)
        a[3:6] = np.clip(0.8 * err / ORI_SCALE, -1.0, 1.0)
        a[6] = grip
        return a

    def _set(self, phase: str) -> None:
        logger.debug("t=%d %s -> %s", self.t, self.phase, phase)
        self.phase = phase
        self.phase_t = 0

    def _yaw_now(self, raw_obs: dict[str, Any]) -> float:
        assert self._r0 is not None  # noqa: S101  set at reset (narrows the type)
        r = _quat_xyzw_to_mat(raw_obs["robot0_eef_quat"]) @ self._r0.T
        return float(np.arctan2(r[1, 0], r[0, 0]))

    def act(self, raw_obs: dict[str, Any]) -> np.ndarray:
        pos = np.asarray(raw_obs["robot0_eef_pos"], dtype=np.float64)
        if self._r0 is None:
            self._r0 = _quat_xyzw_to_mat(raw_obs["robot0_eef_quat"])
        action = self._step(raw_obs, pos)
        self._prev_pos = pos.copy()
        self.t += 1
        self.phase_t += 1
        return action

    def _step(self, raw_obs: dict[str, Any], pos: np.ndarray) -> np.ndarray:  # noqa: C901 (a state machine)
        cfg = self.cfg
        if self.phase == "start":
            self._plan = self.plan_grasp()
            self._grip_cmd = -1.0
            self._set("hover")
        plan = self._plan
        assert plan is not None  # noqa: S101  planned above (narrows the type)
        hover = plan.point + np.array([0.0, 0.0, cfg.hover_height])

        if self.phase == "hover":
            # Rims: pre-close to ~4 cm during the approach (the gripper command integrates the sign).
            grip = 0.0
            if plan.rim and self.phase_t < cfg.rim_preclose_steps:
                grip = 1.0
            elif not plan.rim:
                grip = -1.0
            # Rise first if below the hover height, then move across.
            target = hover.copy()
            if np.linalg.norm(pos[:2] - hover[:2]) > 0.03 and pos[2] < hover[2] - 0.02:
                target[:2] = pos[:2]
            a = self._move(raw_obs, target, plan.yaw, grip)
            if (
                np.linalg.norm(pos - hover) < 0.012
                and abs(_wrap_half_pi(self._yaw_now(raw_obs) - plan.yaw)) < 0.06
                and self.phase_t >= cfg.rim_preclose_steps
            ) or self.phase_t > 80:
                self._set("descend")
            return a

        if self.phase == "descend":
            a = self._move(raw_obs, plan.point, plan.yaw, 0.0 if plan.rim else -1.0)
            if np.linalg.norm(pos - plan.point) < 0.006 or self.phase_t > 40:
                self._set("close")
            return a

        if self.phase == "close":
            a = self._move(raw_obs, plan.point, plan.yaw, 1.0)
            if self.phase_t >= 10:
                self._lift_z0 = self._obj_pos(self.goal.obj)[2]
                self._carry_z = self._plan_carry_z(pos)
                self._set("lift")
            return a

        if self.phase == "lift":
            obj = self._obj_pos(self.goal.obj)
            target = np.array([plan.point[0], plan.point[1], self._carry_z])
            a = self._move(raw_obs, target, plan.yaw, 1.0)
            if pos[2] - plan.point[2] > 0.05:
                if obj[2] - self._lift_z0 < 0.025:
                    return self._retry(raw_obs, "object did not lift")
            if abs(pos[2] - self._carry_z) < 0.015 or self.phase_t > 60:
                self._hold_offset = obj - pos
                self._bottom_below_eef = pos[2] - float(self._corners(self.goal.obj)[:, 2].min())
                self._set("carry")
            return a

        if self.phase == "carry":
            txy, _ = self._target_xy_and_top()
            target = np.array([*(txy - self._hold_offset[:2]), self._carry_z])
            a = self._move(raw_obs, target, plan.yaw, 1.0)
            if self._dropped(pos):
                return self._retry(raw_obs, "object dropped while carrying")
            if np.linalg.norm(pos[:2] - target[:2]) < 0.008 or self.phase_t > 90:
                self._set("lower")
            return a

        if self.phase == "lower":
            txy, ttop = self._target_xy_and_top()
            release_z = ttop + cfg.release_height + self._bottom_below_eef
            target = np.array([*(txy - self._hold_offset[:2]), release_z])
            a = self._move(raw_obs, target, plan.yaw, 1.0)
            if self._dropped(pos):
                return self._retry(raw_obs, "object dropped while lowering")
            if (
                pos[2] - release_z < 0.006
                or (self.phase_t > 3 and self._object_in_contact_with_scene())
                or self.phase_t > 60
            ):
                self._release_pos = pos.copy()
                self._set("release")
            return a

        if self.phase == "release":
            a = self._move(raw_obs, self._release_pos, plan.yaw, -1.0)
            if self.phase_t >= 10:
                self._set("retreat")
            return a

        if self.phase == "retreat":
            target = self._release_pos + np.array([0.0, 0.0, 0.08])
            a = self._move(raw_obs, target, plan.yaw, -1.0)
            if np.linalg.norm(pos - target) < 0.01 or self.phase_t > 40:
                self._set("wait")
            return a

        if self.phase == "wait":
            if self.failure is None and self.goal_index + 1 < len(self.goals):
                self.goal_index += 1  # next placement of a multi-object task
                self.retries = 0
                self._set("start")
                return self._step(raw_obs, pos)
            self.finished = True
            return self._move(raw_obs, self._release_pos + np.array([0.0, 0.0, 0.08]), plan.yaw, -1.0)

        if self.phase == "reopen":
            # Open and rise before planning the regrasp from the (possibly moved) object pose.
            target = self._release_pos + np.array([0.0, 0.0, 0.06])
            a = self._move(raw_obs, target, plan.yaw, -1.0)
            if self.phase_t >= 10:
                self._plan = self.plan_grasp()
                self._set("hover")
            return a

        raise RuntimeError(f"unknown phase {self.phase}")

    def _dropped(self, pos: np.ndarray) -> bool:
        obj = self._obj_pos(self.goal.obj)
        return bool(np.linalg.norm(obj - pos - self._hold_offset) > 0.05)

    def _retry(self, raw_obs: dict[str, Any], why: str) -> np.ndarray:
        logger.debug("t=%d retry %d: %s", self.t, self.retries + 1, why)
        pos = np.asarray(raw_obs["robot0_eef_pos"], dtype=np.float64)
        self._release_pos = pos.copy()
        if self.retries >= self.cfg.max_retries:
            self.failure = why
            self._set("wait")
            return self._move(raw_obs, pos, self._plan.yaw if self._plan else 0.0, -1.0)
        self.retries += 1
        self._set("reopen")
        return self._move(raw_obs, pos, self._plan.yaw if self._plan else 0.0, -1.0)

    def _plan_carry_z(self, pos: np.ndarray) -> float:
        """eef height that keeps the held object's bottom above obstacles between grasp and target."""
        g = self.goal
        assert self._plan is not None  # noqa: S101  planned before it moves (narrows the type)
        obj_bottom = float(self._corners(g.obj)[:, 2].min())
        below = pos[2] - obj_bottom
        start = self._plan.point[:2]
        txy, ttop = self._target_xy_and_top()
        exclude = {g.obj}
        pts = self._obstacle_points(exclude)
        highest = ttop
        if len(pts):
            seg = txy - start
            ls = float(seg @ seg)
            t = np.clip(((pts[:, :2] - start) @ seg) / ls, 0.0, 1.0) if ls > 1e-9 else np.zeros(len(pts))
            dist = np.linalg.norm(pts[:, :2] - (start + t[:, None] * seg), axis=1)
            near = dist < 0.08
            if near.any():
                highest = max(highest, float(pts[near, 2].max()))
        return float(max(highest + self.cfg.carry_margin + below, pos[2] + 0.06))


@dataclass
class ExpertResult:
    success: bool
    steps: int
    actions: np.ndarray  # (T, 7) float32
    observations: list[dict[str, Any]]  # per action, the observation it was chosen on
    retries: int
    failure: str | None


def run_expert(
    env: Any,
    init_state_index: int,
    *,
    config: ExpertConfig | None = None,
    keep_observations: bool = False,
    extra_steps_after_success: int = 0,
) -> ExpertResult:
    """Roll the expert out in a :class:`clients.sim.libero_env.LiberoEpisodeEnv` until success or the limit."""
    obs = env.reset(init_state_index)
    expert = PickPlaceExpert(env.raw_env, config)
    actions: list[np.ndarray] = []
    observations: list[dict[str, Any]] = []
    success = done = False
    while not done:
        a = expert.act(env.last_raw_obs)
        if keep_observations:
            observations.append(obs)
        actions.append(a.astype(np.float32))
        obs, success, done = env.step(a)
    return ExpertResult(
        success=bool(success),
        steps=len(actions),
        actions=np.stack(actions) if actions else np.zeros((0, 7), np.float32),
        observations=observations,
        retries=expert.retries,
        failure=None if success else (expert.failure or f"not solved in phase {expert.phase}"),
    )
