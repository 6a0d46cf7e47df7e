"""Success detectors of every skill, judged on the privileged state (pure jnp, batched).

The env judges an episode after it has *settled*: when it ends (terminate or step limit) the
world runs ``EnvConfig.settle_periods`` more control periods with the last controls held
(:mod:`robotics_transformer.sim.env`), so an object let go of has landed and an object still
gripped is still gripped. Each rule follows the paper's meaning of the skill; thresholds are
here or in :mod:`robotics_transformer.sim.layout` (L.):

- **released** (used below): the object touches neither finger pad nor the palm (MuJoCo
  contacts) and its centre moves slower than ``L.SETTLED_MAX_SPEED`` (5 cm/s). Why: "placed"
  means the robot let go and the object stays there by itself; an object held 1 cm above a
  surface, or pressed down by the hand, is not placed.
- **held** (used by pick): both finger pads touch the object and the fingers' actuator targets
  are at least ``L.HOLD_MIN_SQUEEZE`` (2 mm) inside the pads' position, i.e. the object
  between the fingers is what stops them. Why: an object scooped onto, or hooked by, a
  closed or open hand is not grasped.
- **resting on the counter**: the centre at most ``L.RESTING_MAX_HEIGHT`` (3 cm) above its
  upright resting height, not below the counter top, inside the counter's extent.

Skills:

- pick X: X's centre at least ``L.LIFT_HEIGHT`` (5 cm) above where it started, and held.
- move X near Y: the gap between their footprints (centre distance in the counter plane minus
  both footprint radii) at most ``NEAR_GAP`` (6 cm); X moved at least ``NEAR_MIN_MOVE``
  (5 cm; episodes start with the footprints >= 18 cm apart) and is resting on the counter,
  released; Y's centre moved at most ``L.TARGET_MAX_DRIFT`` (3 cm). Why: the rule must not
  be symmetric (moving Y next to X is the reverse instruction, another task).
- knock X over: X's long axis at least ``L.KNOCKED_MIN_TILT_DEG`` (60 deg) from vertical,
  its centre at most ``KNOCKED_MAX_HEIGHT`` (5 cm) above its lying height over the counter
  (fallen on the counter, not held tilted in the air) and no gripper part touching it.
- place X upright: X's long axis within ``L.UPRIGHT_MAX_TILT_DEG`` (20 deg) of vertical,
  resting on the counter, released.
- open / close the D drawer: drawer D pulled out at least ``L.DRAWER_OPEN_MIN`` (15 cm) /
  at most ``L.DRAWER_CLOSED_MAX`` (4 cm); other drawers do not count.
- place X into a bowl B: X's centre within B's inner radius (counter plane) and between
  ``INSIDE_MIN_HEIGHT`` (-1 cm) and ``INSIDE_MAX_HEIGHT`` (4 cm) above its resting height on
  B's floor, X released; B resting on the counter, untouched by the gripper, its centre moved
  at most ``L.TARGET_MAX_DRIFT``. Why the lower bound and B's rules: a bowl held over X, or
  put down on top of X, also has X "within its radius and not above its floor".
- place X into drawer D: X's centre inside D's tray (x, y) and between ``INSIDE_MIN_HEIGHT``
  and ``INSIDE_MAX_HEIGHT`` above its resting height on the tray floor, released.
- pick X from R and place on the counter: X resting on the counter outside every bowl,
  released.

:func:`judge` also names what an agent did instead (read by the evaluation's failure modes):
``not_released`` (the skill's goal pose reached, but the object still touches the gripper or
moves), ``not_held`` (pick: lifted but not held between the fingers), ``moved_target_instead``
(move near / place into a bowl: the target moved more than ``L.TARGET_MAX_DRIFT`` and more
than the object).
"""

from __future__ import annotations

import flax.struct
import jax.numpy as jnp
import numpy as np

from robotics_transformer.sim import geometry
from robotics_transformer.sim import layout as L
from robotics_transformer.sim import objects as objects_lib
from robotics_transformer.sim.privileged import Privileged
from robotics_transformer.sim.tasks import Skill

NEAR_GAP = 0.06            # move near: footprint-to-footprint gap
NEAR_MIN_MOVE = 0.05       # move near: the object's own displacement
KNOCKED_MAX_HEIGHT = 0.05  # knock over: centre above its lying height on the counter
INSIDE_MAX_HEIGHT = 0.04   # place into: centre at most this above its resting height inside
INSIDE_MIN_HEIGHT = -0.01  # ... and at least this (below: the receptacle is on top of it)

# Skills whose goal is an object left somewhere (judged with "released").
_PLACE_LIKE = (Skill.MOVE_NEAR, Skill.KNOCK_OVER, Skill.PLACE_UPRIGHT, Skill.PLACE_INTO,
               Skill.PICK_FROM)


@flax.struct.dataclass
class Judgement:
  """[N] verdicts of :func:`judge`.

  Attributes:
    success: bool, the task is done (module docstring).
    goal_pose: bool, the skill's goal pose is reached ignoring release / hold (pick: lifted).
    released: bool, the object touches no gripper part and is (nearly) still.
    held: bool, the object is squeezed between both finger pads.
    not_released, not_held, moved_target_instead: bool, what the agent did instead (module
      docstring); False where success.
    object_moved, target_moved: float, displacement of the object / target object from
      reset (metres; 0 without a target object).
  """
  success: jnp.ndarray
  goal_pose: jnp.ndarray
  released: jnp.ndarray
  held: jnp.ndarray
  not_released: jnp.ndarray
  not_held: jnp.ndarray
  moved_target_instead: jnp.ndarray
  object_moved: jnp.ndarray
  target_moved: jnp.ndarray


def _take(x: jnp.ndarray, i: jnp.ndarray) -> jnp.ndarray:
  """x[n, i[n]] for a leading world axis."""
  return jnp.take_along_axis(x, jnp.maximum(i, 0).reshape((-1,) + (1,) * (x.ndim - 1)),
                             axis=1)[:, 0]


def _on_counter_extent(p: jnp.ndarray) -> jnp.ndarray:
  """[N] centre above the counter top and inside its x / y extent."""
  return (p[:, 2] >= L.COUNTER_TOP_Z) & (p[:, 0] >= L.COUNTER_FRONT_X) & (
      p[:, 0] <= L.COUNTER_BACK_X) & (jnp.abs(p[:, 1]) <= L.COUNTER_HALF_WIDTH)


def _resting_on_counter(p: jnp.ndarray, rest: jnp.ndarray) -> jnp.ndarray:
  return (p[:, 2] - (L.COUNTER_TOP_Z + rest) <= L.RESTING_MAX_HEIGHT) & _on_counter_extent(p)


def _released(view: Privileged, i: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
  """([N] no gripper part touches object i, [N] ... and it moves slower than settled)."""
  untouched = ~jnp.any(_take(view.gripper_touch, i), axis=-1)
  speed = jnp.linalg.norm(_take(view.object_vel, i), axis=-1)
  return untouched, untouched & (speed <= L.SETTLED_MAX_SPEED)


def judge(view: Privileged, skill: jnp.ndarray, obj: jnp.ndarray,
          target_object: jnp.ndarray, drawer: jnp.ndarray, initial_pos: jnp.ndarray
          ) -> Judgement:
  """Every world's verdict in the current state (rules: module docstring).

  Args:
    view: the worlds' privileged state.
    skill, obj, target_object, drawer: [N] task fields (see ``TaskTable``; -1 = none).
    initial_pos: [N, O, 3] object positions at reset.
  """
  arrays = objects_lib.object_arrays()
  footprint = jnp.asarray(arrays.footprint_radius)
  rest = jnp.asarray(arrays.rest_height)
  lying = jnp.asarray(arrays.lying_height)
  inner = jnp.asarray(arrays.bowl_inner_radius)
  safe_obj, safe_tgt = jnp.maximum(obj, 0), jnp.maximum(target_object, 0)
  has_target = target_object >= 0

  p, q = _take(view.object_pos, obj), _take(view.object_pos, target_object)
  object_moved = jnp.linalg.norm(p - _take(initial_pos, obj), axis=-1)
  target_moved = jnp.where(
      has_target, jnp.linalg.norm(q - _take(initial_pos, target_object), axis=-1), 0.0)
  tilt = geometry.tilt_degrees(_take(view.object_xmat, obj))
  rest_obj = rest[safe_obj]
  resting = _resting_on_counter(p, rest_obj)
  untouched, released = _released(view, obj)
  planar = jnp.linalg.norm(p[:, :2] - q[:, :2], axis=-1)
  target_stayed = target_moved <= L.TARGET_MAX_DRIFT

  # Pick: lifted, and held between the fingers.
  touch = _take(view.gripper_touch, obj)
  squeeze = view.finger_opening - view.finger_target
  held = touch[:, 0] & touch[:, 1] & (squeeze >= L.HOLD_MIN_SQUEEZE)
  lifted = p[:, 2] - _take(initial_pos, obj)[:, 2] >= L.LIFT_HEIGHT

  near_pose = (planar - footprint[safe_obj] - footprint[safe_tgt] <= NEAR_GAP) & resting & (
      object_moved >= NEAR_MIN_MOVE) & target_stayed
  knocked_pose = (tilt >= L.KNOCKED_MIN_TILT_DEG) & _on_counter_extent(p) & (
      p[:, 2] - (L.COUNTER_TOP_Z + lying[safe_obj]) <= KNOCKED_MAX_HEIGHT)
  upright_pose = (tilt <= L.UPRIGHT_MAX_TILT_DEG) & resting

  opening = _take(view.drawer_opening, drawer)
  opened = opening >= L.DRAWER_OPEN_MIN
  closed = opening <= L.DRAWER_CLOSED_MAX

  # Place into a bowl: X low inside the bowl, the bowl on the counter where it was.
  floor_top = q[:, 2] + objects_lib.BOWL_FLOOR_HALF_THICKNESS
  above_bowl_floor = p[:, 2] - floor_top - rest_obj
  bowl_untouched, _ = _released(view, target_object)
  bowl_in_place = _resting_on_counter(q, rest[safe_tgt]) & bowl_untouched & target_stayed
  in_bowl = (planar <= inner[safe_tgt]) & (above_bowl_floor <= INSIDE_MAX_HEIGHT) & (
      above_bowl_floor >= INSIDE_MIN_HEIGHT) & bowl_in_place
  # Place into a drawer: X inside the tray, on its floor.
  local = p - _take(view.drawer_pos, drawer)
  t = L.DRAWER_FRONT_HALF_THICKNESS
  above_tray_floor = local[:, 2] - L.DRAWER_TRAY_FLOOR_Z - rest_obj
  in_drawer = (local[:, 0] >= t) & (local[:, 0] <= t + L.DRAWER_TRAY_DEPTH) & (
      jnp.abs(local[:, 1]) <= L.DRAWER_TRAY_HALF_WIDTH) & (
          above_tray_floor <= INSIDE_MAX_HEIGHT) & (above_tray_floor >= INSIDE_MIN_HEIGHT)
  into_pose = jnp.where(drawer >= 0, in_drawer, in_bowl)
  # Out of every bowl (a bowl target, or any bowl for drawers: they are not in the drawer).
  bowls = np.nonzero(arrays.is_bowl)[0]
  bowl_dist = jnp.linalg.norm(p[:, None, :2] - view.object_pos[:, bowls, :2], axis=-1)
  outside_bowls = jnp.all(bowl_dist > inner[bowls][None], axis=-1)
  counter_pose = resting & outside_bowls

  skills = [Skill.PICK, Skill.MOVE_NEAR, Skill.KNOCK_OVER, Skill.PLACE_UPRIGHT,
            Skill.OPEN_DRAWER, Skill.CLOSE_DRAWER, Skill.PLACE_INTO, Skill.PICK_FROM]
  is_skill = [skill == s for s in skills]
  goal_pose = jnp.select(is_skill, [lifted, near_pose, knocked_pose, upright_pose, opened,
                                    closed, into_pose, counter_pose], default=False)
  let_go = jnp.where(skill == Skill.KNOCK_OVER, untouched, released)
  place_like = jnp.isin(skill, jnp.asarray([int(s) for s in _PLACE_LIKE]))
  success = jnp.select(
      [skill == Skill.PICK, place_like],
      [lifted & held, goal_pose & let_go], default=goal_pose)
  moved_target_instead = ~success & has_target & (
      (skill == Skill.MOVE_NEAR) | ((skill == Skill.PLACE_INTO) & (drawer < 0))) & (
          target_moved > L.TARGET_MAX_DRIFT) & (target_moved > object_moved)
  return Judgement(
      success=success, goal_pose=goal_pose, released=released, held=held,
      not_released=~success & place_like & goal_pose & ~let_go,
      not_held=~success & (skill == Skill.PICK) & lifted & ~held,
      moved_target_instead=moved_target_instead, object_moved=object_moved,
      target_moved=target_moved)


def skill_success(view: Privileged, skill: jnp.ndarray, obj: jnp.ndarray,
                  target_object: jnp.ndarray, drawer: jnp.ndarray,
                  initial_pos: jnp.ndarray) -> jnp.ndarray:
  """[N] bool: has each world's task succeeded in the current state? (:func:`judge`)."""
  return judge(view, skill, obj, target_object, drawer, initial_pos).success
