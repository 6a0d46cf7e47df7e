"""Success detectors on hand-built world states: accept successes, reject near misses and the
exploits of issue 26 (held above a surface, pressed down, the reversed move near, a bowl over
the object, a can held tilted, a can scooped onto the hand)."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from robotics_transformer.sim import layout as L
from robotics_transformer.sim import objects
from robotics_transformer.sim.privileged import Privileged
from robotics_transformer.sim.success import (INSIDE_MAX_HEIGHT, NEAR_GAP, NEAR_MIN_MOVE,
                                              judge)
from robotics_transformer.sim.tasks import Skill

O = len(objects.OBJECTS)
COKE, SPONGE, BOWL = (objects.object_index(n) for n in ("coke can", "sponge", "white bowl"))
REST = objects.object_arrays().rest_height
LYING = objects.object_arrays().lying_height
FOOT = objects.object_arrays().footprint_radius
HALF_WIDTH = objects.object_arrays().grasp_width / 2
# Drawer front-panel centres when closed (the scene's drawer body origins).
DRAWER_CLOSED = np.asarray([[L.COUNTER_FRONT_X - L.DRAWER_FRONT_HALF_THICKNESS,
                             L.CABINET_Y_CENTRE, z] for z in L.DRAWER_FRONT_Z])
LEFT, RIGHT, PALM = (True, False, False), (False, True, False), (False, False, True)
PINCH = (True, True, False)
# A bowl standing on the counter (body origin at the centre of its floor disc).
BOWL_ON_COUNTER = np.asarray([0.7, 0.2, L.COUNTER_TOP_Z + objects.BOWL_FLOOR_HALF_THICKNESS])


def _tilt(deg):
  a = math.radians(deg)
  return np.asarray([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _world(positions=None, tilt=None, drawers=(0.0, 0.0, 0.0), touch=None, speed=None,
           fingers=(0.05, 0.05)):
  """One world: object positions / tilts (degrees about x), drawer openings, gripper touches
  (object -> (left, right, palm)), object speeds (m/s, along x) and (finger opening, finger
  target)."""
  pos = np.tile(np.asarray([[5.0, 5.0, 0.0]]), (O, 1)) + np.arange(O)[:, None] * [1, 0, 0]
  for i, p in (positions or {}).items():
    pos[i] = p
  xmat = np.tile(np.eye(3), (O, 1, 1))
  for i, deg in (tilt or {}).items():
    xmat[i] = _tilt(deg)
  vel = np.zeros((O, 3))
  for i, v in (speed or {}).items():
    vel[i, 0] = v
  contact = np.zeros((O, 3), bool)
  for i, parts in (touch or {}).items():
    contact[i] = parts
  opening = np.asarray(drawers, float)
  return dict(object_pos=pos, object_xmat=xmat, object_vel=vel, drawer_opening=opening,
              drawer_pos=DRAWER_CLOSED - opening[:, None] * [1, 0, 0],
              finger_opening=np.float32(fingers[0]), finger_target=np.float32(fingers[1]),
              gripper_touch=contact)


_JUDGE = jax.jit(judge)
BATCH = 6   # every call is padded to this many worlds: one compilation


def _judge(worlds, skill, obj=-1, target=-1, drawer=-1, initial=None, field="success"):
  """``field`` of the Judgement of each world (``initial``: reset positions, default: the
  world's own positions, i.e. nothing moved)."""
  count = len(worlds)
  worlds = list(worlds) + [worlds[-1]] * (BATCH - count)
  stacked = {k: jnp.asarray(np.stack([w[k] for w in worlds])) for k in worlds[0]}
  n = len(worlds)
  view = Privileged(tcp_pos=jnp.zeros((n, 3)), base_pose=jnp.zeros((n, 3)), **stacked)
  full = lambda v: jnp.full((n,), v, jnp.int32)  # noqa: E731
  pos = np.asarray(stacked["object_pos"])
  initial = pos if initial is None else np.broadcast_to(initial, pos.shape)
  out = _JUDGE(view, full(skill), full(obj), full(target), full(drawer), jnp.asarray(initial))
  return np.asarray(getattr(out, field)).tolist()[:count]


def on_counter(i, x=0.7, y=0.0, dz=0.0):
  return np.asarray([x, y, L.COUNTER_TOP_Z + REST[i] + dz])


def _in_bowl(i, dz=0.0):
  return BOWL_ON_COUNTER + [0.01, 0.0, objects.BOWL_FLOOR_HALF_THICKNESS + REST[i] + dz]


def _squeezing(i):
  """Finger opening at the object's half width, target fully closed."""
  return (float(HALF_WIDTH[i]), 0.0)


# --- pick -----------------------------------------------------------------------------------

def test_pick_needs_the_lift_and_the_grasp():
  start = _world({COKE: on_counter(COKE)})["object_pos"]
  held = lambda dz: _world({COKE: on_counter(COKE, dz=dz)}, touch={COKE: PINCH},  # noqa: E731
                           fingers=_squeezing(COKE))
  worlds = [held(dz) for dz in (0.0, 0.03, 0.06, 0.2)]
  assert _judge(worlds, Skill.PICK, COKE, initial=start) == [False, False, True, True]


def test_pick_rejects_a_can_scooped_or_hooked_by_the_hand():
  start = _world({COKE: on_counter(COKE)})["object_pos"]
  up = on_counter(COKE, dz=0.1)
  worlds = [
      _world({COKE: up}, {COKE: 80}, touch={COKE: PALM}),             # tipped onto the palm
      _world({COKE: up}, touch={COKE: LEFT}, fingers=_squeezing(COKE)),  # hooked on one finger
      # Wedged between open fingers that are not closing on it (targets where the pads are).
      _world({COKE: up}, touch={COKE: PINCH}, fingers=(0.04, 0.04)),
      _world({COKE: up}),                                             # lifted, touching nothing
      _world({COKE: up}, touch={COKE: PINCH}, fingers=_squeezing(COKE)),  # a real grasp
  ]
  assert _judge(worlds, Skill.PICK, COKE, initial=start) == [False] * 4 + [True]
  assert _judge(worlds, Skill.PICK, COKE, initial=start, field="not_held") == [True] * 4 + [
      False]


# --- move near ------------------------------------------------------------------------------

def _near_case(moved, x_of_target=0.7, **kw):
  """COKE next to SPONGE (gap 2 cm); COKE started ``moved`` metres further along y."""
  end = {COKE: on_counter(COKE, y=FOOT[COKE] + FOOT[SPONGE] + 0.02),
         SPONGE: on_counter(SPONGE, x=x_of_target)}
  start = dict(end)
  start[COKE] = end[COKE] + [0.0, moved, 0.0]
  start[SPONGE] = on_counter(SPONGE)
  return _world(end, **kw), _world(start)["object_pos"]


def test_move_near_distance_and_resting():
  gap = lambda d: FOOT[COKE] + FOOT[SPONGE] + d  # noqa: E731
  start = _world({COKE: on_counter(COKE, y=0.4), SPONGE: on_counter(SPONGE)})["object_pos"]
  worlds = [_world({COKE: on_counter(COKE, y=gap(NEAR_GAP - 0.01)), SPONGE: on_counter(SPONGE)}),
            _world({COKE: on_counter(COKE, y=gap(NEAR_GAP + 0.01)), SPONGE: on_counter(SPONGE)}),
            # Near, but still held 10 cm above the counter.
            _world({COKE: on_counter(COKE, y=gap(0.0), dz=0.1), SPONGE: on_counter(SPONGE)})]
  assert _judge(worlds, Skill.MOVE_NEAR, COKE, SPONGE, initial=start) == [True, False, False]


def test_move_near_is_not_symmetric():
  # Final scene: COKE beside SPONGE. Which one moved decides.
  end = {COKE: on_counter(COKE, y=FOOT[COKE] + FOOT[SPONGE] + 0.02), SPONGE: on_counter(SPONGE)}
  coke_moved = {**end, COKE: end[COKE] + [0.0, 0.3, 0.0]}
  sponge_moved = {**end, SPONGE: end[SPONGE] - [0.0, 0.3, 0.0]}
  worlds = [_world(end), _world(end)]
  starts = np.stack([_world(coke_moved)["object_pos"], _world(sponge_moved)["object_pos"]])
  got = [_judge([w], Skill.MOVE_NEAR, COKE, SPONGE, initial=s)[0] for w, s in zip(worlds, starts)]
  assert got == [True, False]
  assert _judge([worlds[1]], Skill.MOVE_NEAR, COKE, SPONGE, initial=starts[1],
                field="moved_target_instead") == [True]


def test_move_near_needs_the_object_moved_and_the_target_kept():
  cases = [_near_case(0.2), _near_case(NEAR_MIN_MOVE - 0.01),
           _near_case(0.2, x_of_target=0.7 + L.TARGET_MAX_DRIFT + 0.01),   # target pushed
           _near_case(0.2, x_of_target=0.7 + L.TARGET_MAX_DRIFT - 0.01)]
  got = [_judge([w], Skill.MOVE_NEAR, COKE, SPONGE, initial=s)[0] for w, s in cases]
  assert got == [True, False, False, True]


# --- never letting go (every place-like skill) ----------------------------------------------

def _place_cases():
  """(skill, obj, target, drawer, final positions, tilts, drawers, start positions)."""
  opening = (0.0, 0.25, 0.0)
  middle_inside = DRAWER_CLOSED[1] - [0.25, 0, 0] + [0.1, 0.0, L.DRAWER_TRAY_FLOOR_Z
                                                    + REST[SPONGE]]
  far = on_counter(COKE, x=0.9, y=-0.3)
  return [
      (Skill.PLACE_UPRIGHT, COKE, -1, -1, {COKE: on_counter(COKE)}, (0, 0, 0),
       {COKE: [0.7, 0.0, L.COUNTER_TOP_Z + LYING[COKE]]}),
      (Skill.MOVE_NEAR, COKE, SPONGE, -1,
       {COKE: on_counter(COKE, y=FOOT[COKE] + FOOT[SPONGE] + 0.02), SPONGE: on_counter(SPONGE)},
       (0, 0, 0), {COKE: far, SPONGE: on_counter(SPONGE)}),
      (Skill.PLACE_INTO, SPONGE, BOWL, -1, {BOWL: BOWL_ON_COUNTER, SPONGE: _in_bowl(SPONGE)},
       (0, 0, 0), {BOWL: BOWL_ON_COUNTER, SPONGE: far}),
      (Skill.PLACE_INTO, SPONGE, -1, 1, {SPONGE: middle_inside}, opening, {SPONGE: far}),
      (Skill.PICK_FROM, COKE, BOWL, -1,
       {BOWL: BOWL_ON_COUNTER, COKE: on_counter(COKE, x=0.8, y=-0.2)}, (0, 0, 0),
       {BOWL: BOWL_ON_COUNTER, COKE: _in_bowl(COKE)}),
  ]


def _variants(final, drawers, obj):
  """The placed pose released; held 1.2 cm above it; pressed down on it; still sliding."""
  lifted = {**final, obj: np.asarray(final[obj]) + [0.0, 0.0, 0.012]}
  return [_world(final, drawers=drawers),
          _world(lifted, drawers=drawers, touch={obj: PINCH}, fingers=_squeezing(obj)),
          _world(final, drawers=drawers, touch={obj: PALM}),
          _world(final, drawers=drawers, touch={obj: LEFT}),
          _world(final, drawers=drawers, speed={obj: 2 * L.SETTLED_MAX_SPEED})]


def test_placing_needs_the_object_released_and_at_rest():
  for skill, obj, target, drawer, final, drawers, start in _place_cases():
    initial = _world(start, drawers=drawers)["object_pos"]
    worlds = _variants(final, drawers, obj)
    got = _judge(worlds, skill, obj, target, drawer, initial=initial)
    assert got == [True, False, False, False, False], (skill, got)
    flagged = _judge(worlds, skill, obj, target, drawer, initial=initial, field="not_released")
    assert flagged == [False, True, True, True, True], (skill, flagged)


# --- place into ----------------------------------------------------------------------------

def test_place_into_bowl():
  start = _world({BOWL: BOWL_ON_COUNTER, SPONGE: on_counter(SPONGE, y=-0.3)})["object_pos"]
  worlds = [_world({BOWL: BOWL_ON_COUNTER, SPONGE: _in_bowl(SPONGE)}),
            _world({BOWL: BOWL_ON_COUNTER, SPONGE: _in_bowl(SPONGE, INSIDE_MAX_HEIGHT + 0.05)}),
            _world({BOWL: BOWL_ON_COUNTER, SPONGE: [0.9, 0.2, _in_bowl(SPONGE)[2]]})]
  assert _judge(worlds, Skill.PLACE_INTO, SPONGE, BOWL, initial=start) == [True, False, False]


def test_place_into_bowl_rejects_the_bowl_brought_to_the_object():
  sponge = on_counter(SPONGE, x=0.8, y=-0.2)
  start = _world({BOWL: BOWL_ON_COUNTER, SPONGE: sponge})["object_pos"]
  over = sponge + [0.0, 0.0, 0.08]
  on_top = sponge + [0.0, 0.0, REST[SPONGE] + objects.BOWL_FLOOR_HALF_THICKNESS]
  worlds = [_world({BOWL: over, SPONGE: sponge}, touch={BOWL: PINCH},
                   fingers=_squeezing(BOWL)),                          # held over the object
            _world({BOWL: over, SPONGE: sponge}),                      # ... not even touched
            _world({BOWL: on_top, SPONGE: sponge}),                    # put down on top of it
            _world({BOWL: on_top, SPONGE: sponge}, tilt={BOWL: 10})]
  assert _judge(worlds, Skill.PLACE_INTO, SPONGE, BOWL, initial=start) == [False] * 4
  assert _judge(worlds, Skill.PLACE_INTO, SPONGE, BOWL, initial=start,
                field="moved_target_instead") == [True] * 4


def test_place_into_bowl_needs_the_bowl_left_on_the_counter():
  start = _world({BOWL: BOWL_ON_COUNTER, SPONGE: on_counter(SPONGE, y=-0.3)})["object_pos"]
  inside = {BOWL: BOWL_ON_COUNTER, SPONGE: _in_bowl(SPONGE)}
  raised = {BOWL: BOWL_ON_COUNTER + [0, 0, 0.1], SPONGE: _in_bowl(SPONGE) + [0, 0, 0.1]}
  worlds = [_world(inside), _world(inside, touch={BOWL: PINCH}), _world(raised)]
  assert _judge(worlds, Skill.PLACE_INTO, SPONGE, BOWL, initial=start) == [True, False, False]


def test_place_into_drawer_and_wrong_drawer():
  opening = (0.0, 0.25, 0.0)
  middle = DRAWER_CLOSED[1] - [0.25, 0, 0]
  inside = middle + [0.1, 0.0, L.DRAWER_TRAY_FLOOR_Z + REST[SPONGE]]
  top_inside = DRAWER_CLOSED[0] + [0.1, 0.0, L.DRAWER_TRAY_FLOOR_Z + REST[SPONGE]]
  worlds = [_world({SPONGE: inside}, drawers=opening),
            _world({SPONGE: on_counter(SPONGE)}, drawers=opening),
            _world({SPONGE: inside - [0, 0, 0.03]}, drawers=opening)]   # under the tray floor
  assert _judge(worlds, Skill.PLACE_INTO, SPONGE, drawer=1) == [True, False, False]
  assert _judge([_world({SPONGE: inside}, drawers=opening)], Skill.PLACE_INTO, SPONGE,
                drawer=0) == [False]
  assert _judge([_world({SPONGE: top_inside})], Skill.PLACE_INTO, SPONGE, drawer=0) == [True]


# --- knock over, place upright, drawers, pick from -------------------------------------------

def test_knock_over_and_upright_tilts():
  tilts = (0, 15, 45, 70, 90)
  standing = _world({COKE: on_counter(COKE)})["object_pos"]
  lying = [0.7, 0.0, L.COUNTER_TOP_Z + LYING[COKE]]
  worlds = [_world({COKE: on_counter(COKE) if d < 60 else lying}, {COKE: d}) for d in tilts]
  assert _judge(worlds, Skill.KNOCK_OVER, COKE, initial=standing) == [False, False, False,
                                                                      True, True]
  assert _judge(worlds, Skill.PLACE_UPRIGHT, COKE) == [True, True, False, False, False]
  held = [_world({COKE: on_counter(COKE, dz=0.1)})]
  assert _judge(held, Skill.PLACE_UPRIGHT, COKE) == [False]


def test_knock_over_needs_the_can_fallen_on_the_counter_and_let_go():
  standing = _world({COKE: on_counter(COKE)})["object_pos"]
  lying = np.asarray([0.7, 0.0, L.COUNTER_TOP_Z + LYING[COKE]])
  worlds = [_world({COKE: lying}, {COKE: 90}),
            _world({COKE: lying + [0, 0, 0.15]}, {COKE: 70}, touch={COKE: PINCH},
                   fingers=_squeezing(COKE)),                    # picked up, held tilted
            _world({COKE: lying}, {COKE: 90}, touch={COKE: PALM}),   # pinned by the hand
            _world({COKE: [0.3, 0.0, LYING[COKE]]}, {COKE: 90}),     # rolled onto the floor
            _world({COKE: lying}, {COKE: 90}, speed={COKE: 0.3})]     # still rolling: fine
  assert _judge(worlds, Skill.KNOCK_OVER, COKE, initial=standing) == [True, False, False,
                                                                      False, True]
  assert _judge(worlds, Skill.KNOCK_OVER, COKE, initial=standing,
                field="not_released") == [False, False, True, False, False]


def test_drawers_open_close_and_wrong_drawer():
  worlds = [_world(drawers=(0.2, 0.0, 0.0)), _world(drawers=(0.0, 0.2, 0.0)),
            _world(drawers=(0.1, 0.0, 0.0)), _world(drawers=(0.02, 0.0, 0.0))]
  assert _judge(worlds, Skill.OPEN_DRAWER, drawer=0) == [True, False, False, False]
  assert _judge(worlds, Skill.CLOSE_DRAWER, drawer=0) == [False, True, False, True]


def test_pick_from_and_place_on_counter():
  in_bowl = _in_bowl(COKE)
  start = _world({BOWL: BOWL_ON_COUNTER, COKE: in_bowl})["object_pos"]
  worlds = [_world({BOWL: BOWL_ON_COUNTER, COKE: on_counter(COKE, x=0.8, y=-0.2)}),
            _world({BOWL: BOWL_ON_COUNTER, COKE: in_bowl}),
            _world({BOWL: BOWL_ON_COUNTER, COKE: on_counter(COKE, x=0.8, y=-0.2, dz=0.1)}),
            _world({BOWL: BOWL_ON_COUNTER, COKE: [0.3, 0.0, 0.06]})]          # on the floor
  assert _judge(worlds, Skill.PICK_FROM, COKE, BOWL, initial=start) == [True, False, False,
                                                                         False]
