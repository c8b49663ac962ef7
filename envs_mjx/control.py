"""End-effector control: 7-DoF pose actions -> joint targets by damped-least-squares IK on MJX
Jacobians, then physics substeps at a fixed control rate. Pure JAX: jit-, vmap- and TPU-lowerable.

Action convention (`[..., 7]`, float32):

* `action[0:3]`: the `ee` site position (the point between the finger pads) in the world frame, m.
* `action[3:6]`: the `ee` frame orientation as extrinsic XYZ Euler angles (roll, pitch, yaw) in
  the world frame: `R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`. The `ee` frame's z axis points out of the
  fingers and its y axis is the fingers' closing direction, so `(pi, 0, yaw)` points the gripper
  straight down with the fingers closing along the line `(sin yaw, -cos yaw, 0)` (world y at
  yaw 0). Roll wraps at +-pi there: (pi, 0, 0) and (-pi, 0, 0) are the same pose.
* `action[6]`: gripper opening in [0, 1]: 1 fully open (8 cm between the pads), 0 closed.

In `mode="delta"`, `action[0:6]` in [-1, 1] is a displacement of the *current* `ee` pose: position
`+ action[0:3] * delta_pos_scale` (world frame) and rotation `R = Rxyz(action[3:6] *
delta_rot_scale) @ R_current` (a world-frame rotation); the gripper stays absolute (as in CALVIN).

Control runs at `ControlConfig.control_hz` (30 Hz, CALVIN's rate) with `substeps` physics steps of
the scene's timestep in between (8 x 1/240 s by default). The IK warm-starts from the previous joint
targets (`data.ctrl`), so an env must set `ctrl` to `scene.home_ctrl` (or another consistent
target) at reset.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx.mjcf import FINGER_TRAVEL
from envs_mjx.scene import Scene

MODES = ("absolute", "delta")


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """How actions become joint targets and physics steps. Validated on construction."""

    mode: str = "absolute"  # "absolute" pose targets or "delta" displacements (module doc)
    control_hz: float = 30.0  # control rate; substeps = 1 / (control_hz * timestep) must be whole
    ik_iters: int = 4  # damped-least-squares iterations per control step
    ik_damping: float = 0.02  # DLS damping lambda: dq = J^T (J J^T + lambda^2 I)^-1 err
    ik_max_step: float = 0.4  # largest joint change per IK iteration (rad, max-norm)
    nullspace_gain: float = 0.05  # per-iteration pull toward the home posture, in J's null space
    limit_margin: float = 0.02  # joint targets stay this far (rad) inside the joint limits
    delta_pos_scale: float = 0.02  # delta mode: metres per unit of action[0:3] (CALVIN: 0.02)
    delta_rot_scale: float = 0.05  # delta mode: radians per unit of action[3:6] (CALVIN: 0.05)
    workspace_low: tuple[float, float, float] = (-0.1, -0.7, 0.0)  # targets are clipped to this
    workspace_high: tuple[float, float, float] = (0.9, 0.7, 0.8)  # box (world frame, m)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"ControlConfig.mode must be one of {MODES}, got {self.mode!r}")
        if not self.control_hz > 0:
            raise ValueError(f"ControlConfig.control_hz must be > 0, got {self.control_hz}")
        if self.ik_iters < 1:
            raise ValueError(f"ControlConfig.ik_iters must be >= 1, got {self.ik_iters}")
        for field in ("ik_damping", "nullspace_gain", "limit_margin"):
            if getattr(self, field) < 0:
                raise ValueError(f"ControlConfig.{field} must be >= 0, got {getattr(self, field)}")
        for field in ("ik_max_step", "delta_pos_scale", "delta_rot_scale"):
            if not getattr(self, field) > 0:
                raise ValueError(f"ControlConfig.{field} must be > 0, got {getattr(self, field)}")
        if (
            len(self.workspace_low) != 3
            or len(self.workspace_high) != 3
            or any(lo >= hi for lo, hi in zip(self.workspace_low, self.workspace_high, strict=True))
        ):
            raise ValueError(
                "ControlConfig.workspace_low/high must be 3 values each with low < high, got "
                f"{self.workspace_low} / {self.workspace_high}"
            )

    def substeps(self, scene: Scene) -> int:
        """Physics steps per control step for `scene`; raises unless the rates divide evenly."""
        dt = float(scene.mj_model.opt.timestep)
        n = 1.0 / (self.control_hz * dt)
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(
                f"control_hz={self.control_hz} needs a whole number of physics steps of "
                f"{dt:.6g} s for scene {scene.name!r}, got {n:.4f}"
            )
        return int(round(n))


# ----------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------


def euler_to_mat(rpy: jax.Array) -> jax.Array:
    """Extrinsic XYZ Euler angles `[..., 3]` -> rotation matrices `[..., 3, 3]` (Rz Ry Rx)."""
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return jnp.stack([jnp.stack(row, -1) for row in rows], -2)


def mat_to_euler(mat: jax.Array) -> jax.Array:
    """Rotation matrices `[..., 3, 3]` -> extrinsic XYZ Euler angles `[..., 3]` in (-pi, pi]."""
    roll = jnp.arctan2(mat[..., 2, 1], mat[..., 2, 2])
    pitch = jnp.arctan2(-mat[..., 2, 0], jnp.hypot(mat[..., 0, 0], mat[..., 1, 0]))
    yaw = jnp.arctan2(mat[..., 1, 0], mat[..., 0, 0])
    return jnp.stack([roll, pitch, yaw], -1)


def rotation_error(target: jax.Array, current: jax.Array) -> jax.Array:
    """World-frame rotation vector `[..., 3]` (axis * angle) taking `current` to `target`.

    Exact for every angle up to pi, so large errors do not shrink the way the small-angle
    `vee(R - R^T) / 2` (= sin(angle) * axis) does.
    """
    r = target @ jnp.swapaxes(current, -1, -2)
    v = jnp.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
    )  # 2 sin(angle) axis
    two_sin = jnp.linalg.norm(v, axis=-1)
    two_cos = jnp.trace(r, axis1=-2, axis2=-1) - 1.0
    angle = jnp.arctan2(two_sin, two_cos)
    # Near pi, v vanishes; there (r + I) / 2 = axis axis^T, whose largest column gives the axis.
    sym = (r + jnp.eye(3)) / 2.0
    k = jnp.argmax(jnp.diagonal(sym, axis1=-2, axis2=-1), axis=-1)
    col = jnp.take_along_axis(sym, k[..., None, None], axis=-1)[..., 0]
    axis_pi = col / jnp.maximum(jnp.linalg.norm(col, axis=-1, keepdims=True), 1e-12)
    axis_pi = jnp.where(jnp.sum(axis_pi * v, -1, keepdims=True) < 0, -axis_pi, axis_pi)
    axis_v = v / jnp.maximum(two_sin, 1e-12)[..., None]
    near_pi = ((two_sin < 1e-3) & (two_cos < 0))[..., None]
    return jnp.where(near_pi, axis_pi, axis_v) * angle[..., None]


# ----------------------------------------------------------------------------------------------
# Kinematics and IK
# ----------------------------------------------------------------------------------------------


def ee_pose(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """The `ee` site's world position `[3]` and rotation `[3, 3]` as stored in `data`.

    Valid after `mjx.forward` / `mjx.kinematics`; after `mjx.step` it is the pose at the start of
    that step (MuJoCo computes positions before integrating).
    """
    return data.site_xpos[scene.ee_site], data.site_xmat[scene.ee_site].reshape(3, 3)


def ee_action(scene: Scene, data: mjx.Data) -> jax.Array:
    """The current `ee` pose and gripper opening as an absolute action `[7]`."""
    pos, rot = ee_pose(scene, data)
    opening = jnp.mean(data.qpos[scene.finger_qpos_adr]) / FINGER_TRAVEL
    return jnp.concatenate([pos, mat_to_euler(rot), opening[None]])


def arm_jacobian(
    scene: Scene, model: mjx.Model, data: mjx.Data
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`ee` position `[3]`, rotation `[3, 3]` and the arm Jacobian `[6, 7]` (rows: linear, then
    angular velocity of the `ee` site per arm joint velocity) at `data.qpos`.

    Runs `mjx.kinematics`, then takes each hinge's column from MJX's joint axes and anchors
    (`xaxis x (p - xanchor)`, `xaxis`): the same columns `mjx.jac` / `mj_jacSite` give for hinge
    joints, without the centre-of-mass pass (`mjx.com_pos`) that `mjx.jac` needs.
    """
    data = mjx.kinematics(model, data)
    pos, rot = ee_pose(scene, data)
    joints = scene.mj_model.dof_jntid[scene.arm_dof_adr]
    axis, anchor = data.xaxis[joints], data.xanchor[joints]  # [7, 3] each
    jac = jnp.concatenate([jnp.cross(axis, pos - anchor).T, axis.T], 0)
    return pos, rot, jac


def solve_ik(
    scene: Scene,
    data: mjx.Data,
    target_pos: jax.Array,
    target_rot: jax.Array,
    q_init: jax.Array,
    cfg: ControlConfig = ControlConfig(),
    iters: int | None = None,
    model: mjx.Model | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Damped-least-squares IK for the `ee` site, from `q_init` `[7]`.

    Each iteration linearises at the current joints (`arm_jacobian`), takes the DLS
    step toward `target_pos` `[3]` / `target_rot` `[3, 3]` plus a null-space pull to the home
    posture, caps it at `cfg.ik_max_step` and clips to the joint limits. Only the arm joints of
    `data.qpos` are changed during the solve; other state is read as is. `iters` (default
    `cfg.ik_iters`) may be a traced integer.

    Returns `(q [7], position error [m], rotation error [rad])`, the errors measured at the
    returned `q`.
    """
    model = scene.mjx_model if model is None else model
    iters = cfg.ik_iters if iters is None else iters
    lo = jnp.asarray(scene.arm_limits[:, 0] + cfg.limit_margin)
    hi = jnp.asarray(scene.arm_limits[:, 1] - cfg.limit_margin)
    q_home = jnp.asarray(scene.home_qpos[scene.arm_qpos_adr], jnp.float32)
    eye6 = jnp.eye(6)
    eye7 = jnp.eye(7)

    def linearise(q):
        d = data.replace(qpos=data.qpos.at[scene.arm_qpos_adr].set(q))
        pos, rot, jac = arm_jacobian(scene, model, d)
        err = jnp.concatenate([target_pos - pos, rotation_error(target_rot, rot)])
        return err, jac

    def body(_, q):
        err, jac = linearise(q)
        jjt = jac @ jac.T + cfg.ik_damping**2 * eye6
        pinv = jac.T @ jnp.linalg.solve(jjt, eye6)  # [7, 6]
        dq = pinv @ err + (eye7 - pinv @ jac) @ (cfg.nullspace_gain * (q_home - q))
        dq = dq * jnp.minimum(1.0, cfg.ik_max_step / (jnp.max(jnp.abs(dq)) + 1e-9))
        return jnp.clip(q + dq, lo, hi)

    q = jax.lax.fori_loop(0, iters, body, jnp.clip(q_init, lo, hi))
    err, _ = linearise(q)
    return q, jnp.linalg.norm(err[:3]), jnp.linalg.norm(err[3:])


def action_to_target(
    scene: Scene, data: mjx.Data, action: jax.Array, cfg: ControlConfig, model: mjx.Model
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Action `[7]` -> (target position [3], target rotation [3, 3], gripper ctrl in metres)."""
    action = jnp.asarray(action, jnp.float32)
    if action.shape != (7,):
        raise ValueError(
            f"action must have shape [7] (xyz, roll-pitch-yaw, gripper) per world, got "
            f"{action.shape}; vmap control_step over a batch of worlds"
        )
    gripper = jnp.clip(action[6], 0.0, 1.0) * FINGER_TRAVEL
    if cfg.mode == "absolute":
        pos, rot = action[:3], euler_to_mat(action[3:6])
    else:
        cur = mjx.kinematics(model, data)
        cur_pos, cur_rot = ee_pose(scene, cur)
        delta = jnp.clip(action[:6], -1.0, 1.0)
        pos = cur_pos + delta[:3] * cfg.delta_pos_scale
        rot = euler_to_mat(delta[3:6] * cfg.delta_rot_scale) @ cur_rot
    pos = jnp.clip(pos, jnp.asarray(cfg.workspace_low), jnp.asarray(cfg.workspace_high))
    return pos, rot, gripper


def control_step(
    scene: Scene,
    data: mjx.Data,
    action: jax.Array,
    cfg: ControlConfig = ControlConfig(),
    model: mjx.Model | None = None,
) -> mjx.Data:
    """One control step: IK for `action` `[7]`, set `ctrl`, then `cfg.substeps(scene)` physics
    steps. Pure; jit with `static_argnames=("scene", "cfg")` and vmap over `data` / `action`.

    `model` (default `scene.mjx_model`) may be a per-world randomised copy of the scene's model.
    """
    model = scene.mjx_model if model is None else model
    n_sub = cfg.substeps(scene)
    pos, rot, gripper = action_to_target(scene, data, action, cfg, model)
    q_prev = data.ctrl[scene.arm_actuators]
    q, _, _ = solve_ik(scene, data, pos, rot, q_prev, cfg, model=model)
    ctrl = data.ctrl.at[scene.arm_actuators].set(q).at[scene.gripper_actuator].set(gripper)
    data = data.replace(ctrl=ctrl)
    return jax.lax.fori_loop(0, n_sub, lambda _, d: mjx.step(model, d), data)


@functools.cache
def batched_control_step(scene: Scene, cfg: ControlConfig = ControlConfig()):
    """`jit(vmap(control_step))` over a leading world axis of `data` and `action`, cached per
    (scene, cfg) so that every caller in a process shares one compiled program per batch shape.

    Inputs are not donated: callers may keep the previous state (e.g. to select resets).
    """
    return jax.jit(jax.vmap(functools.partial(control_step, scene, cfg=cfg)))


def home_action(scene: Scene) -> np.ndarray:
    """The absolute action that holds the home pose (gripper open), computed on the host."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_kinematics(m, d)
    rot = d.site_xmat[scene.ee_site].reshape(3, 3)
    rpy = np.asarray(mat_to_euler(jnp.asarray(rot)))
    return np.concatenate([d.site_xpos[scene.ee_site], rpy, [1.0]]).astype(np.float32)
