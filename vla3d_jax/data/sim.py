"""Synthetic episodes from the MJX scenes: scripted experts rolled out in batch, with every view
rendered every few control steps, turned into schema `Episode`s on the host.

    recorder = Recorder(RecordConfig(suite="calvin"))
    episodes, stats = recorder.record(seed=0, first_index=0, task_ids=ids)

One jitted program per suite: a `lax.scan` over frames, each an inner `lax.scan` over
`frame_every` control steps (expert action -> IK -> physics), with the camera run once per frame.
A world stops moving at its first success (it holds still, so the frame after its success shows
the final state) and its episode then ends with one terminal step whose frame is that final
state. Failed and diverged episodes are counted and dropped.
"""

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vla3d_jax.data.schema import Episode, ObjectRef, find_span
from vla3d_jax.tokens import ActionBounds, BoxBounds

SUITES = ("calvin", "rlbench")

# The sim scenes' workspace, metres in their world frame (robot base at the origin, x across the
# table to the cabinet at x = 0.76): the controller's target box (`envs_mjx.control.ControlConfig`
# workspace_low / workspace_high), so every object, fixture and reachable target lies inside it.
# It is what `<loc>` bins, clouds, the 3D encoder's voxel coordinates and action positions cover.
# The generic `BoxBounds()` (x and y in [-0.5, 0.5]) would clip the far row of blocks, the
# sliding cabinet and the lightbulb, and spend half its x bins behind the robot.
SIM_WORKSPACE = BoxBounds(lo=(-0.1, -0.7, 0.0), hi=(0.9, 0.7, 0.8))
# Action bins for the sim scenes: positions over the workspace; the experts grasp top-down (roll
# near pi), so the roll window is centred on pi, where the generic (-pi, pi] window would flip
# between its first and last bin.
SIM_ACTION_BOUNDS = ActionBounds(
    xyz_lo=SIM_WORKSPACE.lo,
    xyz_hi=SIM_WORKSPACE.hi,
    rot_lo=(0.0, -math.pi, -math.pi),
    rot_hi=(2 * math.pi, math.pi, math.pi),
)

# How language names each segmented object (RLBench cups get their colour at record time).
_PHRASES = {
    "red_block": "the red block",
    "blue_block": "the blue block",
    "pink_block": "the pink block",
    "drawer": "the drawer",
    "slider": "the sliding door",
    "button": "the button",
    "switch": "the switch",
    "led": "the led light",
    "lightbulb": "the light bulb",
    "knife": "the knife",
    "chopping_board": "the chopping board",
    "umbrella": "the umbrella",
    "umbrella_stand": "the umbrella stand",
}


@dataclasses.dataclass(frozen=True)
class RecordConfig:
    """What the recorder simulates and renders."""

    suite: str = "calvin"  # "calvin" (playtable, 33 tasks) or "rlbench" (3 tasks)
    tasks: tuple[str, ...] = ()  # task names to record; () = every task of the suite
    max_steps: int = 360  # control steps (30 Hz) an expert gets per episode
    frame_every: int = 6  # a frame every this many control steps (5 Hz at 30 Hz)
    image_size: tuple[int, int] = (128, 128)  # (H, W) of every view
    views: tuple[str, ...] = ("front", "wrist")  # camera views, in schema V order
    variation_set: str = "seen"  # rlbench pick_up_cup colours drawn from: seen / unseen / all

    def __post_init__(self):
        if self.suite not in SUITES:
            raise ValueError(f"RecordConfig.suite must be one of {SUITES}, got {self.suite!r}")
        if self.max_steps < 1 or self.frame_every < 1:
            raise ValueError(
                f"RecordConfig.max_steps and frame_every must be >= 1, got "
                f"{self.max_steps} and {self.frame_every}"
            )
        if not self.views:
            raise ValueError("RecordConfig.views must name at least one camera view")

    @property
    def num_frames(self) -> int:
        """Frames rendered per world: one every `frame_every` steps and one after the last."""
        return math.ceil(self.max_steps / self.frame_every) + 1


def make_suite(cfg: RecordConfig):
    """(env, expert) of the suite, rendering `cfg.views` at `cfg.image_size`."""
    from envs_mjx import experts
    from envs_mjx.tasks import playtable, rlbench, rlbench_expert

    common = dict(views=cfg.views, image_size=cfg.image_size)
    if cfg.suite == "calvin":
        env = playtable.PlaytableEnv(playtable.PlaytableConfig(**common))
        return env, experts.playtable_expert(env)
    env = rlbench.RLBenchEnv(
        rlbench.RLBenchConfig(variation=None, variation_set=cfg.variation_set, **common)
    )
    return env, rlbench_expert.rlbench_expert(env)


@functools.lru_cache(maxsize=4)
def recorder_for(cfg: "RecordConfig") -> "Recorder":
    """A shared Recorder per config, so repeated runs in one process compile once."""
    return Recorder(cfg)


class Recorder:
    """Records expert episodes of one suite; see the module docstring."""

    def __init__(self, cfg: RecordConfig):
        self.cfg = cfg
        self.env, self.expert = make_suite(cfg)
        names = cfg.tasks or self.env.task_names
        unknown = [n for n in names if n not in self.env.task_names]
        if unknown:
            raise ValueError(
                f"RecordConfig.tasks: unknown {cfg.suite} tasks {unknown}; "
                f"known: {', '.join(self.env.task_names)}"
            )
        self.task_names = tuple(names)
        self.task_ids = np.array([self.env.task_id(n) for n in names], np.int32)
        self._run = jax.jit(self._program)

    # ------------------------------------------------------------------------ device side

    def _frame(self, state) -> dict[str, jax.Array]:
        from envs_mjx import camera as camlib

        env = self.env
        rgba = jax.vmap(env.geom_rgba)(state.data, state.info)
        out = camlib.render_batch(
            env.camera, env.model, state.data, rgba, state.info["camera_jitter"]
        )
        return {k: out[k] for k in ("rgb", "depth", "seg", "K", "cam2world")}

    def _program(self, keys: jax.Array, task_ids: jax.Array) -> dict[str, Any]:
        env, expert, cfg = self.env, self.expert, self.cfg
        state = jax.vmap(env.reset_task)(keys, task_ids)
        es = jax.vmap(expert.init)(state)
        act = jax.vmap(expert.act)
        step = jax.vmap(functools.partial(env.step, render=False))
        batch = task_ids.shape[0]

        def control(carry, _):
            state, es, stop, first, i = carry
            action, es_new = act(state, es)
            proprio = state.obs["proprio"]
            new = step(state, action)

            def hold(a, b):
                return jnp.where(stop.reshape(stop.shape + (1,) * (a.ndim - 1)), b, a)

            new, es_new = jax.tree.map(hold, (new, es_new), (state, es))
            hit = (new.metrics["success"] > 0) & ~stop
            diverged = new.metrics["diverged"] > 0
            first = jnp.where(hit, i + 1, first)
            stop = stop | hit | diverged
            return (new, es_new, stop, first, i + 1), (action, proprio, diverged)

        def frame(carry, _):
            images = self._frame(carry[0])
            carry, (actions, proprio, diverged) = jax.lax.scan(
                control, carry, None, cfg.frame_every
            )
            return carry, (images, actions, proprio, diverged)

        stop0 = state.metrics["success"] > 0  # an episode that starts solved records nothing
        init = (state, es, stop0, jnp.where(stop0, 0, -1).astype(jnp.int32), jnp.int32(0))
        carry, (images, actions, proprio, diverged) = jax.lax.scan(
            frame, init, None, cfg.num_frames - 1
        )
        state, es, _, first, _ = carry
        last = self._frame(state)
        final_action, _ = act(state, es)

        def time_major(x):  # [F, k, B, ...] -> [B, F * k, ...]
            x = x.reshape((-1,) + x.shape[2:])
            return jnp.moveaxis(x, 0, 1)

        frames = jax.tree.map(
            lambda a, b: jnp.moveaxis(jnp.concatenate([a, b[None]]), 0, 1), images, last
        )
        return {
            "frames": frames,  # [B, F, V, ...]
            "actions": time_major(actions),  # [B, S, 7], S = (F - 1) * frame_every
            "proprio": time_major(proprio),
            "final_action": final_action,  # [B, 7]
            "final_proprio": state.obs["proprio"],
            "first": first,  # [B] steps to success, -1 = none
            "diverged": jnp.any(diverged, axis=(0, 1)).reshape(batch),
            "variation": state.info.get("variation", jnp.zeros(batch, jnp.int32)),
            "target_colour": state.info.get("target_colour", jnp.zeros(batch, jnp.int32)),
            "distractor_colour": state.info.get("distractor_colour", jnp.zeros(batch, jnp.int32)),
        }

    # -------------------------------------------------------------------------- host side

    def episode_key(self, seed: int, index: int) -> jax.Array:
        """The rng of episode `index` of a run: a function of (seed, index) only, so episodes do
        not depend on batch size or on where a resumed run restarted."""
        return jax.random.fold_in(jax.random.key(seed), index)

    def task_of(self, index: int) -> int:
        """Task id of episode `index` (round-robin over the configured tasks)."""
        return int(self.task_ids[index % len(self.task_ids)])

    def record(
        self, seed: int, indices: np.ndarray, pad_to: int | None = None
    ) -> tuple[list[Episode], dict[str, int]]:
        """Roll out episodes `indices` of the run with `seed` in one batch; return the successful
        ones as validated Episodes (in index order) and counts of kept / failed / diverged.

        `pad_to` pads the batch (with repeats of the first index, whose results are dropped) so
        that a short last batch reuses the compiled program.
        """
        indices = np.asarray(indices, np.int64)
        if len(indices) == 0:
            raise ValueError("record: no episode indices given")
        padded = indices
        if pad_to is not None and len(indices) < pad_to:
            padded = np.concatenate([indices, np.full(pad_to - len(indices), indices[0])])
        keys = jax.vmap(lambda i: self.episode_key(seed, i))(jnp.asarray(padded, jnp.uint32))
        ids = jnp.asarray([self.task_of(int(i)) for i in padded], jnp.int32)
        out = jax.device_get(self._run(keys, ids))
        episodes, counts = [], {"kept": 0, "failed": 0, "diverged": 0}
        for b, index in enumerate(indices):
            first = int(out["first"][b])
            if bool(out["diverged"][b]) and first < 0:
                counts["diverged"] += 1
                continue
            if first < 1:  # no success in the budget (or solved at reset: nothing to learn)
                counts["failed"] += 1
                continue
            episodes.append(self._episode(out, b, int(index), seed, first))
            counts["kept"] += 1
        return episodes, counts

    def _episode(self, out: dict, b: int, index: int, seed: int, first: int) -> Episode:
        cfg, env = self.cfg, self.env
        k = cfg.frame_every
        task_id = self.task_of(index)
        name = env.task_names[task_id]
        # Steps 0..first-1 act; step `first` is the terminal one, observed in the final state
        # (after success the world held still, so what was recorded at `first` is that state).
        steps = first + 1
        actions = np.concatenate([out["actions"][b], out["final_action"][b][None]])
        proprio = np.concatenate([out["proprio"][b], out["final_proprio"][b][None]])
        frames_before = math.ceil(first / k)  # frames at steps 0, k, ... below `first`
        keep = list(range(frames_before)) + [min(frames_before, cfg.num_frames - 1)]
        frame_steps = np.array([f * k for f in range(frames_before)] + [first], np.int32)
        f = {key: np.asarray(v[b][keep]) for key, v in out["frames"].items()}
        variation = int(out["variation"][b])
        instruction, objects = self._language(name, variation, out, b)
        return Episode(
            episode_id=f"{cfg.suite}/{name}/{index:07d}",
            source=f"sim/{'playtable' if cfg.suite == 'calvin' else 'rlbench'}",
            task=name,
            instruction=instruction,
            objects=objects,
            success=True,
            views=tuple(cfg.views),
            frame_steps=frame_steps,
            rgb=f["rgb"].astype(np.uint8),
            depth=f["depth"].astype(np.float32),
            seg=f["seg"].astype(np.int32),
            intrinsics=f["K"].astype(np.float32),
            cam2world=f["cam2world"].astype(np.float32),
            proprio=proprio[:steps].astype(np.float32),
            actions=actions[:steps].astype(np.float32),
            control_hz=float(env.config.control.control_hz),
            metadata={"seed": seed, "index": index, "variation": variation, "task_id": task_id},
        ).validate()

    def _language(self, task: str, variation: int, out: dict, b: int):
        """The instruction and the scene's objects (those the instruction names first)."""
        env, scene = self.env, self.env.scene
        phrases = dict(_PHRASES)
        if self.cfg.suite == "rlbench":
            from envs_mjx.tasks.rlbench import COLOUR_NAMES

            instruction = env.instruction(task, variation)
            phrases["target_cup"] = f"the {COLOUR_NAMES[int(out['target_colour'][b])]} cup"
            phrases["distractor_cup"] = f"the {COLOUR_NAMES[int(out['distractor_colour'][b])]} cup"
        else:
            instruction = env.task(task).instruction
        objects = []
        for seg_id, obj in enumerate(scene.object_names):
            if obj in ("background", "robot"):
                continue
            phrase = phrases[obj]
            span = find_span(instruction, phrase) or find_span(instruction, phrase[4:])
            objects.append(ObjectRef(phrase, seg_id, span))
        objects.sort(key=lambda o: (o.span is None, o.span or (0, 0)))
        return instruction, tuple(objects)
