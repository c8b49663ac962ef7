"""CALVIN-like tasks on the playtable scene: 33 of CALVIN's 34 task types behind one compiled step.

    env = envs_mjx.make("calvin/open_drawer")        # any name in PLAYTABLE_TASK_NAMES
    env = envs_mjx.make("calvin/open_drawer", task=None)   # a random task per episode

Directions in our world frame (`envs_mjx.scene`: x away from the robot, y to its left, z up):
"left" is +y and "right" is -y as the robot sees them, for the slider, pushes and the block
rotations (left = counter-clockwise seen from above, i.e. +yaw about z).

Symbolic state (`symbolic`, int32 [] each): `drawer` CLOSED/OPEN (joint past half its 0.2 m
travel), `slider` RIGHT/LEFT (door centre on -y / +y), `lightbulb` and `led` OFF/ON (scene flags in
`info`), and for each block its location: TABLE, SLIDER (on the table inside the sliding cabinet's
compartment), DRAWER (on the drawer bottom), STACKED (resting on another block, off the table),
GRASPED (touched by a finger pad and by no surface) or OTHER (in flight, fallen).

Success predicates (all against the start snapshot `info["start"]`; thresholds from REFERENCE.md,
fields of `PlaytableConfig`):

* open/close_drawer: drawer joint travel > 0.12 m out / in (the drawer's travel is 0.2 m).
* move_slider_left/right: door travel > 0.15 m along +y / -y (travel is 0.28 m: no scaling needed).
* turn_on/off_lightbulb: the light went off -> on / on -> off. The switch lever sets it: tip pushed
  past +0.2 rad (+x) turns it on, past -0.2 rad off (hysteresis in between).
* turn_on/off_led: the LED went off -> on / on -> off. Each press of the button (down past 60% of
  its 1.5 cm travel, released above 30%) toggles it.
* lift_<c>_block_<from>: the block started at <from> (table / slider / drawer), is now > 0.05 m
  higher and touches a finger pad and nothing else (no table, drawer or other block).
* push_<c>_block_left/right: moved > 0.1 m along +y / -y, still on a surface (table or drawer),
  height within 2 cm of the start.
* rotate_<c>_block_left/right: turned > 60 deg about z (+ / -), its up axis within 30 deg of the
  start's, moved < 5 cm in the plane, resting on a non-robot surface (table, drawer or a block).
* place_in_slider / place_in_drawer: some block not there at the start is now in the cabinet
  compartment (on the table inside it: the compartment has no floor geom) / on the drawer bottom.
* stack_block: some block not stacked at the start now rests on another block, off the table.
* unstack_block: a block stacked at the start touches no other block and rests on a surface.

Not ported: CALVIN's push_into_drawer (a block pushed off the table into the drawer: our drawer
bottom stands 1.4 cm proud of the table, so a push jams against its edge).
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx.mjcf import BUTTON_TRAVEL, DRAWER_TRAVEL, SLIDER_TRAVEL
from envs_mjx.scene import load_scene
from envs_mjx.tasks.base import (
    SceneTaskConfig,
    SceneTaskEnv,
    Sym,
    TaskSpec,
    contact_groups,
    quat_to_mat,
    register_tasks,
    yaw_quat,
)

# ------------------------------------------------------------------------- symbolic values

CLOSED, OPEN = 0, 1  # drawer
RIGHT, LEFT = 0, 1  # slider
OFF, ON = 0, 1  # lightbulb, led
TABLE, SLIDER, DRAWER, STACKED, GRASPED, OTHER = range(6)  # block locations
LOCATIONS = ("table", "slider", "drawer", "stacked", "grasped", "other")
BLOCKS = ("red_block", "blue_block", "pink_block")
COLOURS = ("red", "blue", "pink")
FIXTURE_KEYS = ("drawer", "slider", "lightbulb", "led")
SYM_KEYS = (*FIXTURE_KEYS, *BLOCKS)

# ------------------------------------------------------------------------------- layout
# Table slots: two rows (x) of three (y), clear of the drawer (y < -0.32) and the button
# (y > 0.39), and far enough from the base (x >= 0.3 after a push's drift) for a top-down grasp.
# The sliding cabinet's compartment: x 0.575-0.745, |y| < 0.285 (mjcf.py); three slots inside
# it. One position on the open drawer's bottom.
TABLE_SLOTS = np.array(
    [[0.32, -0.13], [0.32, 0.07], [0.32, 0.27], [0.47, -0.13], [0.47, 0.07], [0.47, 0.27]],
    np.float32,
)
FRONT_SLOTS = 3  # the first three: the row nearest the robot, where pushes happen
SLIDER_SLOTS = np.array([[0.655, -0.19], [0.655, 0.0], [0.655, 0.19]], np.float32)
SLIDER_REGION = ((0.575, 0.745), (-0.285, 0.285))  # compartment (x, y) bounds, m
DRAWER_BLOCK_OFFSET = 0.11  # drawer body -> bottom centre along its slide axis (bottom geom)
BLUE_MAX_YAW = 0.7  # rad: the long blue block stays within this of the x axis (graspable)

# Reset layouts (how the blocks are arranged beyond each task's required locations).
GENERIC, PUSH_LEFT, PUSH_RIGHT, PLACE, STACK, UNSTACK = range(6)

# ------------------------------------------------------------------------------- colours

PALETTES = {  # per geom: render colours drawn per episode when `randomize`
    "red_block": ((0.85, 0.12, 0.1), (0.75, 0.08, 0.1), (0.92, 0.22, 0.15), (0.7, 0.16, 0.12)),
    "blue_block": ((0.12, 0.3, 0.85), (0.1, 0.22, 0.7), (0.2, 0.4, 0.9), (0.15, 0.28, 0.75)),
    "pink_block": ((0.95, 0.45, 0.72), (0.9, 0.5, 0.8), (1.0, 0.55, 0.75), (0.88, 0.4, 0.65)),
    "table": ((0.72, 0.6, 0.45), (0.66, 0.55, 0.42), (0.78, 0.66, 0.52), (0.62, 0.52, 0.4)),
}
LED_RGBA = {OFF: (0.15, 0.15, 0.15, 1.0), ON: (0.1, 0.95, 0.25, 1.0)}
LIGHTBULB_RGBA = {OFF: (0.2, 0.2, 0.15, 1.0), ON: (1.0, 0.93, 0.45, 1.0)}


@dataclasses.dataclass(frozen=True)
class PlaytableConfig(SceneTaskConfig):
    """The CALVIN-like playtable. Thresholds follow CALVIN (REFERENCE.md)."""

    drawer_threshold: float = 0.12  # m of drawer joint travel for open/close
    slider_threshold: float = 0.15  # m of door travel for move_slider_*
    lift_threshold: float = 0.05  # m a lifted block rises above its start
    push_threshold: float = 0.1  # m a pushed block moves along y
    push_max_rise: float = 0.02  # m: a pushed block stays at its height (not carried)
    rotate_threshold_deg: float = 60.0  # rotation about z for rotate_*
    rotate_max_tilt_deg: float = 30.0  # the block's up axis stays this close to the start's
    rotate_max_shift: float = 0.05  # m: a rotated block stays this close to its start (x, y)
    position_noise: float = 0.015  # m, uniform noise on every slot position (when randomize)
    slider_probability: float = 0.3  # P(a block not placed by the task starts in the cabinet)
    switch_on_angle: float = 0.2  # rad: the lever past +this turns the light on, past -this off

    def __post_init__(self):
        super().__post_init__()
        for name in ("drawer_threshold", "slider_threshold", "lift_threshold", "push_threshold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PlaytableConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.drawer_threshold < DRAWER_TRAVEL:
            raise ValueError(f"drawer_threshold must be < the travel {DRAWER_TRAVEL}")
        if not self.slider_threshold < 2 * SLIDER_TRAVEL:
            raise ValueError(f"slider_threshold must be < the travel {2 * SLIDER_TRAVEL}")
        if not 0 <= self.slider_probability <= 1:
            raise ValueError(f"slider_probability must be in [0, 1], got {self.slider_probability}")
        if not 0 <= self.position_noise <= 0.02:
            raise ValueError(f"position_noise must be in [0, 0.02] m, got {self.position_noise}")


# --------------------------------------------------------------------------------- tasks


def _locs(sym: Sym) -> list:
    return [sym[b] for b in BLOCKS]


def gripper_free(sym: Sym):
    """No block is grasped."""
    ok = True
    for loc in _locs(sym):
        ok = ok & (loc != GRASPED)
    return ok


def nothing_stacked(sym: Sym):
    ok = True
    for loc in _locs(sym):
        ok = ok & (loc != STACKED)
    return ok


def _count(sym: Sym, value: int):
    n = 0
    for loc in _locs(sym):
        n = n + (loc == value)
    return n


def carried_block(sym: Sym):
    """The block place/stack tasks move: the grasped one, else the first on the table (in
    BLOCKS order); -1 if none. The experts pick the same block."""
    pick = -1
    for i in reversed(range(len(BLOCKS))):
        pick = jnp.where(sym[BLOCKS[i]] == TABLE, i, pick)
    for i in reversed(range(len(BLOCKS))):
        pick = jnp.where(sym[BLOCKS[i]] == GRASPED, i, pick)
    return pick


def base_block(sym: Sym):
    """The block stack_block stacks onto: the first on the table other than `carried_block`."""
    carried = carried_block(sym)
    pick = -1
    for i in reversed(range(len(BLOCKS))):
        pick = jnp.where((sym[BLOCKS[i]] == TABLE) & (carried != i), i, pick)
    return pick


def _can_place(sym: Sym):
    return (_count(sym, GRASPED) > 0) | (nothing_stacked(sym) & (_count(sym, TABLE) > 0))


def _can_stack(sym: Sym):
    held = (_count(sym, GRASPED) > 0) & (_count(sym, TABLE) > 0)
    return held | (nothing_stacked(sym) & (_count(sym, TABLE) > 1))


def _move_carried(value: int):
    def effect(sym: Sym) -> Sym:
        carried = carried_block(sym)
        return {**sym, **{b: jnp.where(carried == i, value, sym[b]) for i, b in enumerate(BLOCKS)}}

    return effect


def _unstack_effect(sym: Sym) -> Sym:
    return {**sym, **{b: jnp.where(sym[b] == STACKED, TABLE, sym[b]) for b in BLOCKS}}


def _free_and_flat(sym: Sym):
    return gripper_free(sym) & nothing_stacked(sym)


def _tasks() -> tuple[tuple[TaskSpec, dict], ...]:
    """(spec, reset requirements) per task. Requirements: fixture / block values the reset
    sets, the reset layout, the task's block (index or -1)."""
    out = []

    def add(spec: TaskSpec, fix=None, blocks=None, layout=GENERIC, target=-1):
        out.append(
            (spec, {"fix": fix or {}, "blocks": blocks or {}, "layout": layout, "target": target})
        )

    fixtures = (  # (key, (start, end), name, instruction) for each way a fixture moves
        ("drawer", (CLOSED, OPEN), "open_drawer", "pull the handle to open the drawer"),
        ("drawer", (OPEN, CLOSED), "close_drawer", "push the handle to close the drawer"),
        ("slider", (RIGHT, LEFT), "move_slider_left", "push the sliding door to the left side"),
        ("slider", (LEFT, RIGHT), "move_slider_right", "push the sliding door to the right side"),
        ("lightbulb", (OFF, ON), "turn_on_lightbulb", "use the switch to turn on the light bulb"),
        ("lightbulb", (ON, OFF), "turn_off_lightbulb", "use the switch to turn off the light bulb"),
        ("led", (OFF, ON), "turn_on_led", "press the button to turn on the led light"),
        ("led", (ON, OFF), "turn_off_led", "press the button to turn off the led light"),
    )
    for key, (start, end), name, text in fixtures:
        spec = TaskSpec(
            name,
            key,
            text,
            requires={key: (start,)},
            effects={key: end},
            precondition_fn=gripper_free,
        )
        add(spec, fix={key: start})

    for i, (block, colour) in enumerate(zip(BLOCKS, COLOURS, strict=True)):
        for where, loc, text in (
            ("table", TABLE, f"lift the {colour} block from the table"),
            ("slider", SLIDER, f"lift the {colour} block in the sliding cabinet"),
            ("drawer", DRAWER, f"lift the {colour} block from the drawer"),
        ):
            requires = {block: (loc,), **({"drawer": (OPEN,)} if loc == DRAWER else {})}
            add(
                TaskSpec(
                    f"lift_{colour}_block_{where}",
                    "lift",
                    text,
                    requires=requires,
                    effects={block: GRASPED},
                    precondition_fn=_free_and_flat,
                ),
                fix={"drawer": OPEN} if loc == DRAWER else None,
                blocks={i: loc},
                target=i,
            )
    for verb, cat in (("push", "push"), ("rotate", "rotate")):
        for i, (block, colour) in enumerate(zip(BLOCKS, COLOURS, strict=True)):
            for side, layout in (("left", PUSH_LEFT), ("right", PUSH_RIGHT)):
                text = (
                    f"push the {colour} block towards the {side}"
                    if verb == "push"
                    else f"take the {colour} block and rotate it to the {side}"
                )
                add(
                    TaskSpec(
                        f"{verb}_{colour}_block_{side}",
                        cat,
                        text,
                        requires={block: (TABLE,)},
                        effects={block: TABLE},
                        precondition_fn=_free_and_flat,
                    ),
                    blocks={i: TABLE},
                    layout=layout if verb == "push" else GENERIC,
                    target=i,
                )

    add(
        TaskSpec(
            "place_in_slider",
            "place",
            "store the grasped block in the sliding cabinet",
            precondition_fn=_can_place,
            effect_fn=_move_carried(SLIDER),
        ),
        layout=PLACE,
    )
    add(
        TaskSpec(
            "place_in_drawer",
            "place",
            "store the grasped block in the drawer",
            requires={"drawer": (OPEN,)},
            precondition_fn=_can_place,
            effect_fn=_move_carried(DRAWER),
        ),
        fix={"drawer": OPEN},
        layout=PLACE,
    )
    add(
        TaskSpec(
            "stack_block",
            "stack",
            "stack the blocks on top of each other",
            precondition_fn=_can_stack,
            effect_fn=_move_carried(STACKED),
        ),
        layout=STACK,
    )
    add(
        TaskSpec(
            "unstack_block",
            "stack",
            "remove the stacked block",
            precondition_fn=lambda s: gripper_free(s) & (_count(s, STACKED) > 0),
            effect_fn=_unstack_effect,
        ),
        layout=UNSTACK,
    )
    return tuple(out)


_TASKS = _tasks()
PLAYTABLE_TASKS: tuple[TaskSpec, ...] = tuple(spec for spec, _ in _TASKS)
PLAYTABLE_TASK_NAMES = tuple(t.name for t in PLAYTABLE_TASKS)


def _requirement_tables() -> dict[str, np.ndarray]:
    """Per-task reset requirements as arrays indexed by the (traced) task id."""
    fix = np.full((len(_TASKS), len(FIXTURE_KEYS)), -1, np.int32)
    blocks = np.full((len(_TASKS), len(BLOCKS)), -1, np.int32)
    layout = np.zeros(len(_TASKS), np.int32)
    target = np.full(len(_TASKS), -1, np.int32)
    for t, (_, req) in enumerate(_TASKS):
        for key, value in req["fix"].items():
            fix[t, FIXTURE_KEYS.index(key)] = value
        for i, value in req["blocks"].items():
            blocks[t, i] = value
        layout[t], target[t] = req["layout"], req["target"]
    return {"fix": fix, "blocks": blocks, "layout": layout, "target": target}


# ----------------------------------------------------------------------------------- env

# Contact groups for the predicates.
G_TABLE, G_DRAWER, G_RED, G_BLUE, G_PINK, G_PAD_L, G_PAD_R = range(7)
G_BLOCKS = (G_RED, G_BLUE, G_PINK)
NUM_GROUPS = 7


class PlaytableEnv(SceneTaskEnv):
    """The CALVIN-like playtable with every task in `PLAYTABLE_TASKS` (see the module doc).

    info (beyond `SceneTaskEnv`'s): `led_on`, `lightbulb_on` bool [], `button_latch` bool []
    (the button is held down), `geom_rgba` f32 [ngeom, 4] (this episode's colours).
    """

    config: PlaytableConfig

    def __init__(self, config: PlaytableConfig = PlaytableConfig()):
        scene = load_scene("playtable")
        super().__init__(scene, PLAYTABLE_TASKS, config)
        m = scene.mj_model
        self.req = _requirement_tables()
        self.fixture_adr = {k: int(v) for k, v in scene.fixture_qpos_adr.items()}
        self.block_adr = np.array([scene.object_qpos_adr[b] for b in BLOCKS], np.int32)
        self.block_body = np.array([scene.object_bodies[b] for b in BLOCKS], np.int32)
        self.block_half = np.array(
            [m.geom_size[scene.geom_id(b)] for b in BLOCKS], np.float32
        )  # [3, 3] half extents (x, y, z) in the block frame
        # Fixture reference points at joint 0, from a host forward pass of the home keyframe.
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        mujoco.mj_forward(m, d)
        gpos = lambda name: np.array(d.geom_xpos[scene.geom_id(name)], np.float32)  # noqa: E731
        self.drawer_handle0 = gpos("drawer_handle")  # moves by -x * q
        self.slider_handle0 = gpos("slider_handle")  # moves by +y * q
        button_radius = m.geom_size[scene.geom_id("button")][0]
        self.button_top0 = gpos("button") + np.array([0, 0, button_radius], np.float32)
        self.switch_hinge = np.array(d.xpos[scene.body_id("switch")], np.float32)
        bottom = scene.geom_id("drawer_bottom")
        self.drawer_floor_z = float(d.geom_xpos[bottom][2] + m.geom_size[bottom][2])
        self.drawer_body0 = np.array(d.xpos[scene.body_id("drawer")], np.float32)
        groups = np.full(m.ngeom, -1, np.int32)
        for name, g in (
            ("table", G_TABLE),
            ("drawer_bottom", G_DRAWER),
            ("red_block", G_RED),
            ("blue_block", G_BLUE),
            ("pink_block", G_PINK),
            ("pad_left", G_PAD_L),
            ("pad_right", G_PAD_R),
        ):
            groups[scene.geom_id(name)] = g
        self.geom_group = groups
        self.led_geom = scene.geom_id("led")
        self.lightbulb_geom = scene.geom_id("lightbulb")
        self._palette_geoms = np.array([scene.geom_id(n) for n in PALETTES], np.int32)
        self._palettes = np.array([PALETTES[n] for n in PALETTES], np.float32)  # [G, K, 3]
        if self.camera is not None:
            self._base_rgba = np.array(self.camera.geom_rgba, np.float32)
        else:
            self._base_rgba = np.array(m.geom_rgba, np.float32)

    # -------------------------------------------------------------------------- reset

    def reset_scene(self, rng: jax.Array, task_id: jax.Array) -> tuple[mjx.Data, dict]:
        cfg, scene = self.config, self.scene
        keys = iter(jax.random.split(rng, 16))
        fix_req = jnp.asarray(self.req["fix"])[task_id]
        blk_req = jnp.asarray(self.req["blocks"])[task_id]
        layout = jnp.asarray(self.req["layout"])[task_id]
        target = jnp.asarray(self.req["target"])[task_id]
        n = len(BLOCKS)

        fix = jnp.where(fix_req >= 0, fix_req, jax.random.bernoulli(next(keys), 0.5, (4,)))
        drawer, slider, light, led = (fix[i] for i in range(4))
        # Block locations: the task's requirements; layouts that need blocks on the table get
        # them (in a random order); the rest on the table or in the cabinet.
        order = jax.random.permutation(next(keys), n)  # a random priority over the blocks
        rank = jnp.argsort(order)  # rank[b]: b's place in that order
        loc = jnp.where(
            jax.random.uniform(next(keys), (n,)) < cfg.slider_probability, SLIDER, TABLE
        )
        need_table = jnp.select([layout == PLACE, layout == STACK, layout == UNSTACK], [1, 2, 2], 0)
        loc = jnp.where(rank < need_table, TABLE, loc)
        loc = jnp.where(blk_req >= 0, blk_req, loc)
        top, base = order[0], order[1]
        loc = jnp.where((layout == UNSTACK) & (jnp.arange(n) == top), STACKED, loc)

        # Slots: distinct table slots; push tasks put their block in the front row (on the side
        # with room to push) and every other block in the back row.
        noise = cfg.position_noise if cfg.randomize else 0.0
        table_slot = jax.random.permutation(next(keys), len(TABLE_SLOTS))[:n]
        back = FRONT_SLOTS + jax.random.permutation(next(keys), len(TABLE_SLOTS) - FRONT_SLOTS)
        front = jnp.where(layout == PUSH_LEFT, 0, 1) + jax.random.randint(next(keys), (), 0, 2)
        is_push = (layout == PUSH_LEFT) | (layout == PUSH_RIGHT)
        push_slot = jnp.where(jnp.arange(n) == target, front, back[:n])
        table_slot = jnp.where(is_push, push_slot, table_slot)
        slider_slot = jax.random.permutation(next(keys), len(SLIDER_SLOTS))[:n]
        jitter = jax.random.uniform(next(keys), (n, 2), minval=-noise, maxval=noise)

        drawer_q = jnp.where(
            drawer == OPEN,
            DRAWER_TRAVEL - 0.02 * jax.random.uniform(next(keys)),
            0.02 * jax.random.uniform(next(keys)),
        )
        if not cfg.randomize:
            drawer_q = jnp.where(drawer == OPEN, DRAWER_TRAVEL - 0.01, 0.01)
        drawer_centre = jnp.array(
            [self.drawer_body0[0] - drawer_q + DRAWER_BLOCK_OFFSET, self.drawer_body0[1]]
        )
        half = jnp.asarray(self.block_half)
        xy = (
            jnp.select(
                [loc[:, None] == TABLE, loc[:, None] == SLIDER, loc[:, None] == DRAWER],
                [
                    jnp.asarray(TABLE_SLOTS)[table_slot],
                    jnp.asarray(SLIDER_SLOTS)[slider_slot],
                    jnp.broadcast_to(drawer_centre, (n, 2)),
                ],
                jnp.zeros((n, 2)),
            )
            + jitter
        )
        # Blocks start 0.1 mm into their support: MJX reports box-box contacts only when they
        # overlap, and the symbolic state at reset reads contacts.
        z = jnp.where(loc == DRAWER, self.drawer_floor_z, 0.0) + half[:, 2] - 1e-4
        yaw_range = jnp.where(jnp.arange(n) == BLOCKS.index("blue_block"), BLUE_MAX_YAW, jnp.pi)
        yaw = jax.random.uniform(next(keys), (n,), minval=-1.0, maxval=1.0) * yaw_range
        yaw = yaw if cfg.randomize else jnp.zeros(n)
        # The stacked block sits centred on its base, turned like it.
        on_top = jnp.arange(n) == top
        xy = jnp.where(on_top[:, None] & (layout == UNSTACK), xy[base], xy)
        z = jnp.where(on_top & (layout == UNSTACK), z[base] + half[base, 2] + half[:, 2] - 1e-4, z)
        yaw = jnp.where(on_top & (layout == UNSTACK), yaw[base], yaw)

        qpos = jnp.asarray(scene.home_qpos, jnp.float32)
        pose = jnp.concatenate([xy, z[:, None], yaw_quat(yaw)], -1)  # [n, 7]
        for i in range(n):
            qpos = qpos.at[self.block_adr[i] : self.block_adr[i] + 7].set(pose[i])
        slider_q = jnp.where(slider == LEFT, SLIDER_TRAVEL, -SLIDER_TRAVEL)
        slider_q = slider_q - jnp.sign(slider_q) * 0.02 * jax.random.uniform(next(keys))
        switch_q = jnp.where(light == ON, 0.4, -0.4)
        switch_q = switch_q + 0.05 * jax.random.uniform(next(keys), minval=-1, maxval=1)
        if not cfg.randomize:
            slider_q = jnp.where(slider == LEFT, SLIDER_TRAVEL - 0.01, 0.01 - SLIDER_TRAVEL)
            switch_q = jnp.where(light == ON, 0.4, -0.4)
        qpos = qpos.at[self.fixture_adr["drawer"]].set(drawer_q)
        qpos = qpos.at[self.fixture_adr["slider"]].set(slider_q)
        qpos = qpos.at[self.fixture_adr["switch"]].set(switch_q)
        qpos = qpos.at[self.fixture_adr["button"]].set(0.0)
        data = self.make_data(qpos=qpos, ctrl=scene.home_ctrl)

        rgba = jnp.asarray(self._base_rgba)
        if cfg.randomize:
            pick = jax.random.randint(
                next(keys), (len(self._palette_geoms),), 0, self._palettes.shape[1]
            )
            colours = jnp.asarray(self._palettes)[jnp.arange(len(pick)), pick]
            rgba = rgba.at[self._palette_geoms, :3].set(colours)
        info = {
            "led_on": led == ON,
            "lightbulb_on": light == ON,
            "button_latch": jnp.zeros((), bool),
            "geom_rgba": rgba,
        }
        return data, info

    # ---------------------------------------------------------------------- scene state

    def update_info(self, prev_data: mjx.Data, data: mjx.Data, info: dict) -> dict:
        info = super().update_info(prev_data, data, info)
        button = data.qpos[self.fixture_adr["button"]]
        pressed = button < -0.6 * BUTTON_TRAVEL
        released = button > -0.3 * BUTTON_TRAVEL
        toggle = pressed & ~info["button_latch"]
        latch = jnp.where(pressed, True, jnp.where(released, False, info["button_latch"]))
        switch = data.qpos[self.fixture_adr["switch"]]
        on = self.config.switch_on_angle
        light = jnp.where(switch > on, True, jnp.where(switch < -on, False, info["lightbulb_on"]))
        return {
            **info,
            "led_on": info["led_on"] ^ toggle,
            "button_latch": latch,
            "lightbulb_on": light,
        }

    def geom_rgba(self, data: mjx.Data, info: dict) -> jax.Array:
        del data
        rgba = info["geom_rgba"]
        led = jnp.where(info["led_on"], jnp.array(LED_RGBA[ON]), jnp.array(LED_RGBA[OFF]))
        bulb = jnp.where(
            info["lightbulb_on"], jnp.array(LIGHTBULB_RGBA[ON]), jnp.array(LIGHTBULB_RGBA[OFF])
        )
        return rgba.at[self.led_geom].set(led).at[self.lightbulb_geom].set(bulb)

    def touching(self, data: mjx.Data) -> jax.Array:
        """bool [NUM_GROUPS, NUM_GROUPS]: which contact groups (G_*) touch."""
        return contact_groups(data, self.geom_group, NUM_GROUPS, self.config.contact_tol)

    def block_locations(self, data: mjx.Data, touch: jax.Array | None = None) -> jax.Array:
        """int32 [3]: each block's location (TABLE ... OTHER)."""
        touch = self.touching(data) if touch is None else touch
        pos = data.xpos[self.block_body]  # [3, 3]
        (x_lo, x_hi), (y_lo, y_hi) = SLIDER_REGION
        locs = []
        for i, g in enumerate(G_BLOCKS):
            others = [j for j in range(len(BLOCKS)) if j != i]
            on_block = False
            for j in others:
                on_block = on_block | (touch[g, G_BLOCKS[j]] & (pos[i, 2] > pos[j, 2] + 0.01))
            on_table, in_drawer = touch[g, G_TABLE], touch[g, G_DRAWER]
            pads = touch[g, G_PAD_L] | touch[g, G_PAD_R]
            x, y = pos[i, 0], pos[i, 1]
            in_cabinet = (x > x_lo) & (x < x_hi) & (y > y_lo) & (y < y_hi)
            loc = jnp.where(pads, GRASPED, OTHER)
            loc = jnp.where(on_table, jnp.where(in_cabinet, SLIDER, TABLE), loc)
            loc = jnp.where(on_block & ~on_table, STACKED, loc)
            loc = jnp.where(in_drawer, DRAWER, loc)
            locs.append(loc)
        return jnp.stack(locs).astype(jnp.int32)

    def symbolic(self, data: mjx.Data, info: dict) -> Sym:
        drawer = data.qpos[self.fixture_adr["drawer"]] > DRAWER_TRAVEL / 2
        slider = data.qpos[self.fixture_adr["slider"]] > 0
        locs = self.block_locations(data)
        sym = {
            "drawer": jnp.where(drawer, OPEN, CLOSED),
            "slider": jnp.where(slider, LEFT, RIGHT),
            "lightbulb": jnp.where(info["lightbulb_on"], ON, OFF),
            "led": jnp.where(info["led_on"], ON, OFF),
        }
        sym |= {b: locs[i] for i, b in enumerate(BLOCKS)}
        return {k: jnp.asarray(v, jnp.int32) for k, v in sym.items()}

    # ----------------------------------------------------------------------- predicates

    def _block_motion(self, data: mjx.Data, start: dict) -> dict[str, jax.Array]:
        """Per block [3]: displacement [3, 3], yaw change (rad), tilt of the up axis (rad)."""
        pos, pos0 = data.xpos[self.block_body], start["xpos"][self.block_body]
        rot = quat_to_mat(data.xquat[self.block_body])
        rot0 = quat_to_mat(start["xquat"][self.block_body])
        rel = rot @ jnp.swapaxes(rot0, -1, -2)  # world-frame rotation since the start
        yaw = jnp.arctan2(rel[:, 1, 0], rel[:, 0, 0])
        tilt = jnp.arccos(jnp.clip(jnp.sum(rot[:, :, 2] * rot0[:, :, 2], -1), -1.0, 1.0))
        return {"shift": pos - pos0, "yaw": yaw, "tilt": tilt}

    def task_success(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        cfg, start = self.config, info["start"]
        touch = self.touching(data)
        locs = self.block_locations(data, touch)
        sym0 = start["sym"]
        q = {k: data.qpos[a] for k, a in self.fixture_adr.items()}
        q0 = {k: start["qpos"][a] for k, a in self.fixture_adr.items()}
        motion = self._block_motion(data, start)
        out = {}
        drawer = q["drawer"] - q0["drawer"]
        slider = q["slider"] - q0["slider"]
        out["open_drawer"] = drawer > cfg.drawer_threshold
        out["close_drawer"] = drawer < -cfg.drawer_threshold
        out["move_slider_left"] = slider > cfg.slider_threshold
        out["move_slider_right"] = slider < -cfg.slider_threshold
        light0, led0 = sym0["lightbulb"] == ON, sym0["led"] == ON
        out["turn_on_lightbulb"] = info["lightbulb_on"] & ~light0
        out["turn_off_lightbulb"] = ~info["lightbulb_on"] & light0
        out["turn_on_led"] = info["led_on"] & ~led0
        out["turn_off_led"] = ~info["led_on"] & led0

        lifted, pushed_l, pushed_r, rot_l, rot_r = [], [], [], [], []
        rot_thr = math.radians(cfg.rotate_threshold_deg)
        for i, g in enumerate(G_BLOCKS):
            others = [G_BLOCKS[j] for j in range(len(BLOCKS)) if j != i]
            on_block = touch[g, others[0]] | touch[g, others[1]]
            on_surface = touch[g, G_TABLE] | touch[g, G_DRAWER]
            pads = touch[g, G_PAD_L] | touch[g, G_PAD_R]
            shift = motion["shift"][i]
            lifted.append((shift[2] > cfg.lift_threshold) & pads & ~on_surface & ~on_block)
            flat = on_surface & (jnp.abs(shift[2]) < cfg.push_max_rise)
            pushed_l.append(flat & (shift[1] > cfg.push_threshold))
            pushed_r.append(flat & (shift[1] < -cfg.push_threshold))
            upright = motion["tilt"][i] < math.radians(cfg.rotate_max_tilt_deg)
            stays = jnp.linalg.norm(shift[:2]) < cfg.rotate_max_shift
            resting = upright & stays & (on_surface | on_block)
            rot_l.append(resting & (motion["yaw"][i] > rot_thr))
            rot_r.append(resting & (motion["yaw"][i] < -rot_thr))
        for i, (block, colour) in enumerate(zip(BLOCKS, COLOURS, strict=True)):
            for where, loc in (("table", TABLE), ("slider", SLIDER), ("drawer", DRAWER)):
                out[f"lift_{colour}_block_{where}"] = lifted[i] & (sym0[block] == loc)
        for verb, left, right in (("push", pushed_l, pushed_r), ("rotate", rot_l, rot_r)):
            for i, colour in enumerate(COLOURS):
                out[f"{verb}_{colour}_block_left"] = left[i]
                out[f"{verb}_{colour}_block_right"] = right[i]

        def any_block(fn):
            hit = False
            for i, block in enumerate(BLOCKS):
                hit = hit | fn(i, block)
            return hit

        out["place_in_slider"] = any_block(lambda i, b: (locs[i] == SLIDER) & (sym0[b] != SLIDER))
        out["place_in_drawer"] = any_block(lambda i, b: (locs[i] == DRAWER) & (sym0[b] != DRAWER))
        out["stack_block"] = any_block(lambda i, b: (locs[i] == STACKED) & (sym0[b] != STACKED))

        def unstacked(i, block):
            g = G_BLOCKS[i]
            free = ~jnp.any(jnp.stack([touch[g, h] for h in G_BLOCKS if h != g]))
            return (sym0[block] == STACKED) & free & (touch[g, G_TABLE] | touch[g, G_DRAWER])

        out["unstack_block"] = any_block(unstacked)
        return {name: out[name] for name in self.task_names}

    def terms(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        start = info["start"]
        motion = self._block_motion(data, start)
        locs = self.block_locations(data)
        out = {
            f"{k}_travel": data.qpos[a] - start["qpos"][a]
            for k, a in self.fixture_adr.items()
            if k in ("drawer", "slider")
        }
        out["switch_angle"] = data.qpos[self.fixture_adr["switch"]]
        out["led_on"] = info["led_on"]
        out["lightbulb_on"] = info["lightbulb_on"]
        for i, block in enumerate(BLOCKS):
            out[f"{block}/rise"] = motion["shift"][i, 2]
            out[f"{block}/shift_y"] = motion["shift"][i, 1]
            out[f"{block}/turn_deg"] = jnp.degrees(motion["yaw"][i])
            out[f"{block}/location"] = locs[i]
        return out


register_tasks("calvin", PlaytableEnv, PlaytableConfig(), PLAYTABLE_TASKS)
