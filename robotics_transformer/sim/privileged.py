"""Privileged (simulator-only) view of the worlds: object poses and motion, drawers, hand,
base, and which objects touch the gripper.

The success detectors and the scripted experts read this, never the images.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from robotics_transformer.sim import layout as L
from robotics_transformer.sim import objects as objects_lib
from robotics_transformer.sim import scene as scene_lib
from robotics_transformer.sim.scene import SceneIndex

# Gripper parts, in the order of ``Privileged.gripper_touch``'s last axis.
GRIPPER_PARTS = ("gripper:finger_left", "gripper:finger_right", "gripper:palm")
# A contact counts as touching up to this signed distance (metres; MuJoCo reports contacts
# with dist <= margin, and the scene's margins are 0, so this only guards rounding).
TOUCH_MAX_DIST = 1e-3


@flax.struct.dataclass
class Privileged:
  """World state of N worlds (world frame unless noted).

  Attributes:
    object_pos: [N, O, 3] body origins (geom centres).
    object_xmat: [N, O, 3, 3] body rotations.
    object_vel: [N, O, 3] linear velocity of each body origin (m/s; free-joint qvel).
    drawer_opening: [N, 3] how far each drawer is pulled out (top, middle, bottom).
    drawer_pos: [N, 3, 3] drawer body origins (front panel centres).
    tcp_pos: [N, 3] tool centre point (between the finger pads).
    finger_opening: [N] mean distance of each finger's pad from the centre line.
    finger_target: [N] the fingers' commanded distance from the centre line (their actuator
      targets); ``finger_opening - finger_target`` > 0 means the fingers are pressing on
      something between them.
    gripper_touch: bool [N, O, 3] object o is in contact with the left finger, the right
      finger, the palm (the contacts of the last physics step).
    base_pose: [N, 3] base x, y, yaw.
  """
  object_pos: jnp.ndarray
  object_xmat: jnp.ndarray
  object_vel: jnp.ndarray
  drawer_opening: jnp.ndarray
  drawer_pos: jnp.ndarray
  tcp_pos: jnp.ndarray
  finger_opening: jnp.ndarray
  finger_target: jnp.ndarray
  gripper_touch: jnp.ndarray
  base_pose: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class GeomTables:
  """Per-geom lookups for reading contacts (numpy int32 [ngeom]).

  Attributes:
    geom_object: the object index (into ``objects.OBJECTS``) a geom belongs to, else -1.
    geom_gripper_part: index into :data:`GRIPPER_PARTS`, else -1.
  """
  geom_object: np.ndarray
  geom_gripper_part: np.ndarray


def geom_tables(model: mujoco.MjModel) -> GeomTables:
  """:class:`GeomTables` of the classroom model (geoms found by the scene's names)."""
  owner = np.full(model.ngeom, -1, np.int32)
  part = np.full(model.ngeom, -1, np.int32)
  bodies = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, scene_lib.body_name(n)): i
            for i, n in enumerate(objects_lib.OBJECT_NAMES)}
  if min(bodies) < 0:
    raise KeyError("geom_tables: the model lacks an object body of objects.OBJECT_NAMES")
  for g in range(model.ngeom):
    owner[g] = bodies.get(int(model.geom_bodyid[g]), -1)
  for k, name in enumerate(GRIPPER_PARTS):
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if g < 0:
      raise KeyError(f"geom_tables: the model has no geom named {name!r}")
    part[g] = k
  return GeomTables(owner, part)


def gripper_touch(data: mjx.Data, tables: GeomTables, num_worlds: int) -> jnp.ndarray:
  """bool [N, O, 3]: object o touches gripper part k (:data:`GRIPPER_PARTS`) in world n.

  Reads MuJoCo Warp's shared contact buffer (``nacon`` valid rows, each with its world id):
  the contacts found at the start of the last physics step.
  """
  impl = data._impl  # pylint: disable=protected-access
  geom = impl.contact__geom                                         # [C, 2]
  rows = jnp.arange(geom.shape[0])
  valid = (rows < impl.nacon[0]) & (impl.contact__dist <= TOUCH_MAX_DIST)
  owner = jnp.asarray(tables.geom_object)[geom]                     # [C, 2]
  part = jnp.asarray(tables.geom_gripper_part)[geom]
  obj = jnp.where(owner[:, 0] >= 0, owner[:, 0], owner[:, 1])
  prt = jnp.where(owner[:, 0] >= 0, part[:, 1], part[:, 0])
  hit = valid & (obj >= 0) & (prt >= 0)
  num_objects = len(objects_lib.OBJECTS)
  # Rows that are no object-gripper contact scatter out of range and are dropped.
  world = jnp.where(hit, impl.contact__worldid, num_worlds)
  touch = jnp.zeros((num_worlds, num_objects, len(GRIPPER_PARTS)), bool)
  return touch.at[world, jnp.maximum(obj, 0), jnp.maximum(prt, 0)].set(True, mode="drop")


def privileged_view(data: mjx.Data, index: SceneIndex, tables: GeomTables) -> Privileged:
  """Reads a :class:`Privileged` view from batched MJX data."""
  robot_q = data.qpos[:, index.robot_qpos_adr]
  # A free joint's first 3 dofs are the body origin's linear velocity in the world frame.
  lin = index.object_qvel_adr[:, None] + np.arange(3)[None]
  finger_ctrl = data.ctrl[:, -2:]            # the two finger actuators come last
  return Privileged(
      object_pos=data.xpos[:, index.object_body],
      object_xmat=data.xmat[:, index.object_body],
      object_vel=data.qvel[:, lin],
      drawer_opening=data.qpos[:, index.drawer_qpos_adr],
      drawer_pos=data.xpos[:, index.drawer_body],
      tcp_pos=data.site_xpos[:, index.tcp_site],
      finger_opening=0.5 * (robot_q[:, 9] + robot_q[:, 10]),
      finger_target=jnp.mean(finger_ctrl, axis=-1),
      gripper_touch=gripper_touch(data, tables, data.qpos.shape[0]),
      base_pose=robot_q[:, :3],
  )


def drawer_handle_pos(drawer_pos: jnp.ndarray) -> jnp.ndarray:
  """Centre [..., 3] of the free gap between a drawer's front face and its handle bar."""
  offset = jnp.asarray([-L.DRAWER_FRONT_HALF_THICKNESS - L.DRAWER_HANDLE_GAP / 2, 0.0,
                        L.DRAWER_HANDLE_Z_OFFSET])
  return drawer_pos + offset
