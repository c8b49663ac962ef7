"""Baseline policies that run through the rollout engine (`vla3d_jax.eval.rollout`): the scripted
experts (the upper bound), a random policy (the floor) and a small behaviour-cloning policy (a
2D-image + instruction network standing in for the paper's MCIL / LanCon-Learn rows).

    policy = expert_policy(experts.playtable_expert(env))     # privileged: reads the env state
    policy = random_policy(RandomConfig())                    # uniform keyframes in a box
    policy, params, metrics = train_bc(BCConfig(), "calvin")  # records demos, then trains
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from envs_mjx.env import tree_where
from envs_mjx.experts import ExpertState, WaypointExpert
from vla3d_jax.eval.rollout import MODES, Policy, PolicyInput, byte_tokens


def expert_policy(expert: WaypointExpert, name: str = "expert") -> Policy:
    """A scripted expert as a dense, privileged policy with horizon 1: its state machine runs one
    step per call, re-initialised (new plan from the subtask's start snapshot) whenever a world
    starts a new episode or subtask. Same actions as `envs_mjx.experts.rollout`."""

    def init(params, inp: PolicyInput, rng):
        # Every world starts with new_task set, so `act` builds the real state on its first call;
        # placeholders here spare the program a second trace of every task's plan.
        del params, rng
        batch = inp.new_task.shape
        zero = jnp.zeros(batch, jnp.int32)
        return ExpertState(zero, zero, jnp.zeros(batch + (7,), jnp.float32))

    def act(params, es, inp: PolicyInput, rng):
        del params, rng
        es = jax.lax.cond(
            jnp.any(inp.new_task),
            lambda es: tree_where(inp.new_task, jax.vmap(expert.init)(inp.state), es),
            lambda es: es,
            es,
        )
        action, es = jax.vmap(expert.act)(inp.state, es)
        return action[:, None], es

    return Policy(init, act, horizon=1, mode="dense", images=False, privileged=True, name=name)


@dataclasses.dataclass(frozen=True)
class RandomConfig:
    """Uniform absolute targets in a workspace box (defaults: over the tables of both scenes)."""

    low: tuple[float, float, float] = (0.2, -0.5, 0.02)  # m, world frame
    high: tuple[float, float, float] = (0.7, 0.5, 0.35)
    horizon: int = 4  # targets per call
    mode: str = "keyframe"  # targets as keyframes (interpolated) or as dense actions
    top_down: bool = True  # roll pi, pitch 0 and a uniform yaw; False: all angles uniform

    def __post_init__(self):
        if len(self.low) != 3 or len(self.high) != 3:
            raise ValueError(f"RandomConfig.low/high need 3 values, got {self.low}, {self.high}")
        if not all(a < b for a, b in zip(self.low, self.high, strict=True)):
            raise ValueError(f"RandomConfig.low must be < high, got {self.low}, {self.high}")
        if self.mode not in MODES or self.horizon < 1:
            raise ValueError(f"RandomConfig: mode in {MODES} and horizon >= 1, got {self}")


def random_policy(config: RandomConfig = RandomConfig()) -> Policy:
    """Each call draws `horizon` targets per world: xyz uniform in [low, high], orientation
    top-down with a uniform yaw (or three uniform angles), gripper open or closed at random."""
    low, high = jnp.asarray(config.low), jnp.asarray(config.high)
    k = config.horizon

    def sample(rng: jax.Array) -> jax.Array:
        r_pos, r_rot, r_grip = jax.random.split(rng, 3)
        pos = jax.random.uniform(r_pos, (k, 3), jnp.float32, low, high)
        angles = jax.random.uniform(r_rot, (k, 3), jnp.float32, -jnp.pi, jnp.pi)
        if config.top_down:
            angles = angles.at[:, 0].set(jnp.pi).at[:, 1].set(0.0)
        grip = jax.random.bernoulli(r_grip, 0.5, (k, 1)).astype(jnp.float32)
        return jnp.concatenate([pos, angles, grip], -1)

    def init(params, inp, rng):
        del params, inp, rng
        return {}

    def act(params, state, inp, rng):
        del params, inp
        return jax.vmap(sample)(rng), state

    return Policy(init, act, horizon=k, mode=config.mode, images=False, name="random")


# --------------------------------------------------------------------------- behaviour cloning


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """A small 2D behaviour-cloning policy: one camera view (a strided CNN) + the instruction (a
    mean-pooled bag of token embeddings) + the ee pose -> the next `horizon` dense actions, as
    offsets from the current ee pose. Trained with optax on expert demonstrations."""

    view: str = "front"  # the camera view it sees
    image_size: tuple[int, int] = (64, 64)  # (H, W) of that view
    channels: tuple[int, ...] = (16, 32, 64, 64)  # conv widths; every conv has stride 2
    embed: int = 64  # instruction token embedding width
    hidden: int = 256  # MLP width
    horizon: int = 6  # actions predicted per call (the recorder's frame spacing)
    max_tokens: int = 64  # instruction length (byte tokens, 0-padded)
    pos_scale: float = 0.05  # m: xyz offsets are regressed in these units
    rot_scale: float = 0.5  # rad: angle offsets likewise
    dtype: str = "float32"  # compute dtype (params stay float32)
    demos: int = 64  # expert episodes recorded for training (failed ones are dropped)
    demo_steps: int = 360  # step budget of each demonstration
    steps: int = 300  # optimiser steps
    batch_size: int = 64
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4

    def __post_init__(self):
        if len(self.image_size) != 2 or min(self.image_size) < 8 or not self.channels:
            raise ValueError(f"BCConfig: image_size (H, W) >= 8 and channels needed: {self}")
        if min(self.horizon, self.max_tokens, self.demos, self.steps, self.batch_size) < 1:
            raise ValueError(
                f"BCConfig: horizon, max_tokens, demos, steps, batch_size >= 1: {self}"
            )

    def create(self, rngs: nnx.Rngs) -> "BCNet":
        return BCNet(self, rngs=rngs)

    def inputs_spec(self, batch: int) -> dict[str, jax.ShapeDtypeStruct]:
        h, w = self.image_size
        return {
            "image": jax.ShapeDtypeStruct((batch, h, w, 3), jnp.uint8),
            "instruction": jax.ShapeDtypeStruct((batch, self.max_tokens), jnp.int32),
            "ee": jax.ShapeDtypeStruct((batch, 7), jnp.float32),
        }

    def tokenize(self, texts) -> np.ndarray:
        ids = byte_tokens(texts)
        if ids.shape[1] > self.max_tokens:
            raise ValueError(
                f"BCConfig.max_tokens={self.max_tokens} is shorter than an instruction "
                f"({ids.shape[1]} bytes); raise it"
            )
        return np.pad(ids, ((0, 0), (0, self.max_tokens - ids.shape[1])))


BYTE_VOCAB = 257  # byte_tokens ids: 0 = pad, 1..256 = bytes


def _pose_features(ee: jax.Array) -> jax.Array:
    """ee [B, 7] -> [B, 10]: xyz, sin and cos of the angles (continuous through +-pi), gripper."""
    return jnp.concatenate([ee[:, :3], jnp.sin(ee[:, 3:6]), jnp.cos(ee[:, 3:6]), ee[:, 6:]], -1)


class BCNet(nnx.Module):
    """image uint8 [B, H, W, 3], instruction int32 [B, L], ee [B, 7] -> raw outputs [B, K, 7]
    (xyz offset / pos_scale, angle offset / rot_scale, gripper logit)."""

    def __init__(self, cfg: BCConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = jnp.dtype(cfg.dtype)
        widths = (3, *cfg.channels)
        self.convs = nnx.List(
            nnx.Conv(a, b, (3, 3), strides=2, dtype=dtype, rngs=rngs)
            for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.embed = nnx.Embed(BYTE_VOCAB, cfg.embed, dtype=dtype, rngs=rngs)
        width = cfg.channels[-1] + cfg.embed + 10
        self.hidden = nnx.List(
            [
                nnx.Linear(width, cfg.hidden, dtype=dtype, rngs=rngs),
                nnx.Linear(cfg.hidden, cfg.hidden, dtype=dtype, rngs=rngs),
            ]
        )
        self.head = nnx.Linear(cfg.hidden, cfg.horizon * 7, dtype=dtype, rngs=rngs)

    def __call__(self, image: jax.Array, instruction: jax.Array, ee: jax.Array) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        x = image.astype(dtype) / 127.5 - 1.0
        for conv in self.convs:
            x = jax.nn.relu(conv(x))
        x = jnp.mean(x, axis=(1, 2))  # [B, C]
        mask = (instruction > 0).astype(dtype)[..., None]  # [B, L, 1]
        words = jnp.sum(self.embed(instruction) * mask, 1) / jnp.maximum(jnp.sum(mask, 1), 1.0)
        h = jnp.concatenate([x, words, _pose_features(ee).astype(dtype)], -1)
        for layer in self.hidden:
            h = jax.nn.relu(layer(h))
        return self.head(h).reshape(-1, cfg.horizon, 7).astype(jnp.float32)


def bc_decode(cfg: BCConfig, raw: jax.Array, ee: jax.Array) -> jax.Array:
    """Raw outputs [B, K, 7] -> absolute actions [B, K, 7] around the current ee [B, 7]."""
    pos = ee[:, None, :3] + raw[..., :3] * cfg.pos_scale
    rot = ee[:, None, 3:6] + raw[..., 3:6] * cfg.rot_scale
    rot = (rot + jnp.pi) % (2 * jnp.pi) - jnp.pi
    return jnp.concatenate([pos, rot, jax.nn.sigmoid(raw[..., 6:])], -1)


def bc_loss(cfg: BCConfig, raw: jax.Array, ee: jax.Array, actions: jax.Array) -> jax.Array:
    """f32 []: MSE of the scaled offsets + BCE of the gripper (open = opening >= 0.5)."""
    raw = raw.astype(jnp.float32)
    pos = (actions[..., :3] - ee[:, None, :3]) / cfg.pos_scale
    turn = (actions[..., 3:6] - ee[:, None, 3:6] + jnp.pi) % (2 * jnp.pi) - jnp.pi
    rot = turn / cfg.rot_scale
    grip = (actions[..., 6] >= 0.5).astype(jnp.float32)
    mse = jnp.mean((raw[..., :3] - pos) ** 2) + jnp.mean((raw[..., 3:6] - rot) ** 2)
    bce = jnp.mean(optax.sigmoid_binary_cross_entropy(raw[..., 6], grip))
    return mse + bce


def bc_examples(cfg: BCConfig, episodes) -> dict[str, np.ndarray]:
    """Training examples from schema `Episode`s (frames every `horizon` steps, e.g. from
    `vla3d_jax.data.sim.Recorder`): per frame before the last, the view's image, the ee pose at
    its step and the next `horizon` actions (the episode's last action repeats past its end)."""
    out = {"image": [], "instruction": [], "ee": [], "actions": []}
    for ep in episodes:
        if cfg.view not in ep.views:
            raise ValueError(f"episode {ep.episode_id!r} has views {ep.views}, not {cfg.view!r}")
        v = ep.views.index(cfg.view)
        if tuple(ep.rgb.shape[2:4]) != tuple(cfg.image_size):
            raise ValueError(
                f"episode {ep.episode_id!r}: images {list(ep.rgb.shape[2:4])}, BCConfig."
                f"image_size is {list(cfg.image_size)}"
            )
        tokens = cfg.tokenize([ep.instruction])[0]
        T = ep.num_steps
        for f, t in enumerate(ep.frame_steps):
            if t >= T - 1:
                continue
            idx = np.minimum(np.arange(t, t + cfg.horizon), T - 1)
            out["image"].append(ep.rgb[f, v])
            out["instruction"].append(tokens)
            out["ee"].append(ep.proprio[t, :7])
            out["actions"].append(ep.actions[idx])
    if not out["image"]:
        raise ValueError("bc_examples: no training examples in the episodes given")
    return {k: np.stack(v) for k, v in out.items()}


def collect_demos(cfg: BCConfig, suite: str, seed: int = 0):
    """`cfg.demos` expert episodes of `suite` (round-robin over its tasks) recorded in batch,
    the view at `cfg.image_size`, a frame every `cfg.horizon` steps; failures are dropped."""
    from vla3d_jax.data.sim import RecordConfig, Recorder

    record = RecordConfig(
        suite=suite,
        views=(cfg.view,),
        image_size=cfg.image_size,
        frame_every=cfg.horizon,
        max_steps=cfg.demo_steps,
    )
    episodes, _ = Recorder(record).record(seed, np.arange(cfg.demos))
    return episodes


def bc_optimizer(cfg: BCConfig) -> optax.GradientTransformation:
    """AdamW with a cosine decay over `cfg.steps`."""
    schedule = optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps)
    return optax.adamw(schedule, weight_decay=cfg.weight_decay)


def bc_train_step(cfg: BCConfig, graphdef: nnx.GraphDef, tx: optax.GradientTransformation):
    """The pure step `(params, opt_state, data, rng) -> (params, opt_state, loss)`: a batch of
    `cfg.batch_size` examples drawn with `rng` from `data` (`bc_examples` arrays [N, ...])."""

    def loss_fn(params, batch):
        net = nnx.merge(graphdef, params)
        raw = net(batch["image"], batch["instruction"], batch["ee"])
        return bc_loss(cfg, raw, batch["ee"], batch["actions"])

    def step(params, opt_state, data, rng):
        idx = jax.random.randint(rng, (cfg.batch_size,), 0, data["image"].shape[0])
        batch = jax.tree.map(lambda v: v[idx], data)
        loss, grads = jax.value_and_grad(loss_fn)(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return step


def train_bc(
    cfg: BCConfig,
    suite: str | None = None,
    seed: int = 0,
    episodes=None,
    progress: bool = False,
) -> tuple[Policy, nnx.State, dict[str, float]]:
    """Train the BC baseline on `episodes` (default: `collect_demos(cfg, suite, seed)`).

    Returns (policy, params, metrics): pass params to the rollout engine. `bc_optimizer`;
    batches drawn with keys derived from `seed`."""
    if episodes is None:
        if suite is None:
            raise ValueError("train_bc: give episodes or the suite to record them from")
        episodes = collect_demos(cfg, suite, seed)
    data = {k: jnp.asarray(v) for k, v in bc_examples(cfg, episodes).items()}
    model = cfg.create(nnx.Rngs(seed))
    graphdef, params = nnx.split(model, nnx.Param)
    tx = bc_optimizer(cfg)
    opt_state = tx.init(params)
    step = jax.jit(bc_train_step(cfg, graphdef, tx), donate_argnums=(0, 1))
    rng = jax.random.key(seed)
    losses = []
    bar = range(cfg.steps)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, desc="train bc")
    for i in bar:
        params, opt_state, loss = step(params, opt_state, data, jax.random.fold_in(rng, i))
        losses.append(float(loss))
        if not np.isfinite(losses[-1]):
            raise FloatingPointError(f"train_bc: loss is {losses[-1]} at step {i}")
    metrics = {
        "examples": int(data["image"].shape[0]),
        "episodes": len(episodes),
        "first_loss": losses[0],
        "final_loss": float(np.mean(losses[-10:])),
    }
    return bc_policy(cfg, graphdef), params, metrics


def bc_policy(cfg: BCConfig, graphdef: nnx.GraphDef) -> Policy:
    """The BC network as a dense policy: `horizon` actions per call, from `rgb/<view>`, the
    instruction tokens and the ee pose (`proprio[:7]`). params: the network's nnx.Param state."""
    key = f"rgb/{cfg.view}"

    def init(params, inp, rng):
        del params, inp, rng
        return {}

    def act(params, state, inp: PolicyInput, rng):
        del rng
        if key not in inp.obs:
            raise ValueError(f"bc policy needs observation {key!r}; the env has {sorted(inp.obs)}")
        net = nnx.merge(graphdef, params)
        ee = inp.obs["proprio"][:, :7]
        raw = net(inp.obs[key], inp.instruction, ee)
        return bc_decode(cfg, raw, ee), state

    return Policy(init, act, horizon=cfg.horizon, mode="dense", images=True,
                  tokenize=cfg.tokenize, name="bc")  # fmt: skip
