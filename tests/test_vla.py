"""The full VLA model on the tiny debug config: config checks, abstract shapes, where scenes land
in the encoder sequence, the 2D switch, a tiny overfit through the generic train step,
constrained generation into boxes, freezing policies, and lowering for CPU and TPU (with and
without the scene reconstruction head)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from vla3d_jax import tokens
from vla3d_jax.models import decoding, freeze, vla
from vla3d_jax.testing import assert_lowers
from vla3d_jax.train.optimizer import OptimizerConfig, make_optimizer
from vla3d_jax.train.state import TrainState, split_model
from vla3d_jax.train.step import make_train_step

CFG = vla.VLAConfig.debug()  # 1 view of 32x32, 64 points, 4 queries, T5 width 32
B, LP, LA = 2, 12, 10
Q, S = CFG.qformer.num_queries, CFG.max_scenes


def make_batch(cfg: vla.VLAConfig = CFG) -> dict[str, np.ndarray]:
    """Sample 0 has two scenes, sample 1 one (slot 1 padded as the pipeline pads it)."""
    batch = cfg.fake_batch(jax.random.key(0), B, LP, LA)
    views = cfg.encoder.fake_inputs(B * S, seed=3)
    for key, name in (("rgb", "rgb"), ("depth", "depth"), ("K", "intrinsics")):
        batch[key] = np.array(views[name]).reshape(batch[key].shape)
    batch["cam2world"] = np.array(views["cam2world"]).reshape(batch["cam2world"].shape)
    batch["scene_valid"] = np.array([[True, True], [True, False]])
    batch["rgb"][1, 1], batch["depth"][1, 1] = 0, np.inf
    batch["K"][1, 1], batch["cam2world"][1, 1] = np.eye(3), np.eye(4)
    text = cfg.text_ids()
    sc, sc_end, eos = cfg.scene_token_id, cfg.scene_token_id + 1, cfg.t5.eos_id
    prompts = [
        [text[0], sc, sc_end, text[1], text[2], sc, sc_end, text[3], eos],
        [text[4], text[5], sc, sc_end, text[6], eos],
    ]
    batch["prompt_ids"] = np.zeros((B, LP), np.int32)
    for i, p in enumerate(prompts):
        batch["prompt_ids"][i, : len(p)] = p
    batch["prompt_mask"] = batch["prompt_ids"] != cfg.t5.pad_id
    return batch


@functools.cache
def setup(cfg: vla.VLAConfig = CFG):
    graphdef, params = nnx.split(cfg.create(nnx.Rngs(0)))

    @jax.jit
    def forward(params, batch):
        model = nnx.merge(graphdef, params)
        spliced = model.embed_inputs(batch)
        enc_out, enc_mask = model.encode(batch)
        return spliced, enc_out, enc_mask, model.decode(batch["answer_ids"], enc_out, enc_mask)

    return graphdef, params, forward


def test_config_checks_widths_ids_and_propagates_mode_and_dtype():
    enc, qf, t5 = CFG.encoder, CFG.qformer, CFG.t5
    with pytest.raises(ValueError, match="feature_dim=20 must equal qformer.encoder_width=32"):
        vla.VLAConfig(dataclasses.replace(enc, feature_dim=20), qf, t5, CFG.first_special_id)
    with pytest.raises(ValueError, match="out_width=48 must equal t5.d_model=32"):
        vla.VLAConfig(enc, dataclasses.replace(qf, out_width=48), t5, CFG.first_special_id)
    with pytest.raises(ValueError, match="interaction tokens"):
        vla.VLAConfig(enc, qf, t5, first_special_id=t5.vocab_size - 100)
    with pytest.raises(ValueError, match="pad_id=0 falls among"):
        vla.VLAConfig(enc, qf, t5, first_special_id=0)
    with pytest.raises(ValueError, match="mode"):
        vla.VLAConfig.debug(mode="3D")
    cfg = vla.VLAConfig.debug(mode="2d", dtype="bfloat16")
    assert cfg.encoder.mode == "2d"
    assert {cfg.encoder.dtype, cfg.qformer.dtype, cfg.t5.dtype} == {"bfloat16"}
    assert cfg.t5.param_dtype == "float32"
    assert cfg.token_ids().token_of[cfg.scene_token_id] == tokens.SCENE_START
    assert cfg.token_ids().loc[0] == cfg.first_special_id == cfg.t5.vocab_size - 779
    with pytest.raises(ValueError, match="views=2, but the encoder takes 1"):
        CFG.inputs_spec(B, LP, LA, views=2)
    small = vla.VLAConfig.small()
    assert (small.t5.d_model, small.t5.num_encoder_layers, small.encoder.num_points) == (
        512, 6, 1024,
    )  # fmt: skip


def test_with_tokenizer_takes_ids_and_rounds_the_vocabulary():
    class Tok:  # the attributes of vla3d_jax.tokenizer.Tokenizer that the config reads
        vocab_size, pad_id, eos_id, first_special_id = 1000, 0, 1, 200

    cfg = CFG.with_tokenizer(Tok(), vocab_multiple=128)
    assert (cfg.t5.vocab_size, cfg.first_special_id, cfg.scene_token_id) == (1024, 200, 456)
    assert (cfg.t5.pad_id, cfg.t5.eos_id, cfg.t5.decoder_start_id) == (0, 1, 0)


def test_fake_batch_matches_the_spec_and_check_batch_names_bad_fields():
    batch = CFG.fake_batch(jax.random.key(5), 4, LP, LA)
    spec = CFG.inputs_spec(4, LP, LA)
    assert {k: (v.shape, v.dtype) for k, v in batch.items()} == {
        k: (v.shape, v.dtype) for k, v in spec.items()
    }
    vla.check_batch(CFG, batch)
    ids = CFG.token_ids()
    for i in range(4):  # answers follow the mode, prompts hold one <scene> per scene
        answer = batch["answer_ids"][i][batch["answer_mask"][i]]
        assert answer[-1] == CFG.t5.eos_id
        if batch["mode"][i] == decoding.BOX:
            assert tokens.ids_to_box(answer[:-1], ids).ok
        elif batch["mode"][i] == decoding.ACTIONS:
            assert tokens.ids_to_actions(answer[:-1], ids).ok
        n = np.sum(batch["prompt_ids"][i] == CFG.scene_token_id)
        assert n == batch["scene_valid"][i].sum()
    bad = dict(batch, rgb=batch["rgb"].astype(np.float32))
    with pytest.raises(ValueError, match=r"batch\['rgb'\] must be uint8"):
        vla.check_batch(CFG, bad)
    with pytest.raises(ValueError, match="lacks field"):
        vla.check_batch(CFG, {k: v for k, v in batch.items() if k != "K"})


def test_abstract_shapes_and_bfloat16_compute():
    for cfg in (CFG, vla.VLAConfig.debug(dtype="bfloat16")):
        model = nnx.eval_shape(lambda cfg=cfg: cfg.create(nnx.Rngs(0)))
        graphdef, params = nnx.split(model)
        assert {x.dtype for x in jax.tree.leaves(params)} == {jnp.dtype(jnp.float32)}
        spec = cfg.inputs_spec(B, LP, LA)

        def run(params, batch, graphdef=graphdef):
            model = nnx.merge(graphdef, params)
            return model.encode(batch), model(batch), vla.loss_fn(model, batch, jax.random.key(0))

        (enc_out, enc_mask), logits, (loss, metrics) = jax.eval_shape(run, params, spec)
        assert enc_out.shape == (B, LP + S * Q, cfg.t5.d_model) and enc_mask.dtype == jnp.bool_
        assert logits.shape == (B, LA, cfg.t5.vocab_size)
        assert logits.dtype == jnp.dtype(cfg.dtype)
        assert loss.shape == () and loss.dtype == jnp.float32
        assert {"accuracy", "loss_localization", "tokens_key_actions"} <= set(metrics)
        free = jax.eval_shape(
            lambda p, b, g=graphdef: vla.generate(g, p, b, max_len=7, constrained=False),
            params,
            spec,
        )
        assert free.ids.shape == (B, 7) and free.scores.dtype == jnp.float32


def test_scenes_land_after_their_scene_tokens_and_invalid_ones_have_no_effect():
    _, params, forward = setup()
    batch = make_batch()
    spliced, enc, enc_mask, logits = forward(params, batch)

    # Scene slot 1 of sample 0 changes: only its Q positions of the input sequence change.
    changed = dict(batch, rgb=batch["rgb"].copy())
    changed["rgb"][0, 1] = 255 - changed["rgb"][0, 1]
    spliced2, enc2, _, logits2 = forward(params, changed)
    diff = np.any(np.asarray(spliced.embeds != spliced2.embeds), axis=-1)  # [B, T]
    second = int(np.nonzero(batch["prompt_ids"][0] == CFG.scene_token_id)[0][1])
    expect = np.zeros_like(diff)
    expect[0, second + Q + 1 : second + 2 * Q + 1] = True  # behind the first scene's Q slots
    np.testing.assert_array_equal(diff, expect)
    np.testing.assert_array_equal(
        np.asarray(spliced.scene_positions[0, 1]), np.nonzero(expect[0])[0]
    )
    assert not np.allclose(enc[0], enc2[0]) and not np.allclose(logits[0], logits2[0])
    np.testing.assert_allclose(enc[1], enc2[1], atol=1e-6)
    # The masked positions are exactly sample 1's trailing slots of its missing scene.
    assert np.asarray(enc_mask).sum(1).tolist() == [8 + 2 * Q + 1, 5 + Q + 1]

    # Sample 1's slot 1 holds no scene: changing what is in it changes nothing at all.
    ghost = dict(batch, rgb=batch["rgb"].copy(), depth=batch["depth"].copy())
    ghost["rgb"][1, 1], ghost["depth"][1, 1] = 200, 0.5
    _, enc3, _, logits3 = forward(params, ghost)
    np.testing.assert_array_equal(np.asarray(enc3), np.asarray(enc))
    np.testing.assert_array_equal(np.asarray(logits3), np.asarray(logits))
    assert np.all(np.isfinite(np.asarray(logits)))

    # 3D mode reads depth (the 2D test below relies on this being able to fail).
    deeper = dict(batch, depth=batch["depth"] * 1.5)
    assert not np.allclose(forward(params, deeper)[1][0], enc[0])


def test_eager_encode_rejects_scene_tokens_that_do_not_match_the_scenes():
    graphdef, params, _ = setup()
    batch = make_batch()
    batch["scene_valid"] = np.array([[True, False], [True, False]])  # sample 0 has two tokens
    with pytest.raises(ValueError, match=r"sample 0: 2 <scene> token\(s\) for 1 scene"):
        nnx.merge(graphdef, params).encode(batch)


def test_2d_mode_ignores_depth():
    cfg = vla.VLAConfig.debug(mode="2d")
    graphdef, params = nnx.split(cfg.create(nnx.Rngs(0)))
    encode = jax.jit(lambda p, b: nnx.merge(graphdef, p).encode(b)[0])
    batch = make_batch(cfg)
    other = dict(batch, depth=np.full_like(batch["depth"], 0.3))
    np.testing.assert_array_equal(np.asarray(encode(params, batch)), encode(params, other))
    changed = dict(batch, rgb=255 - batch["rgb"])
    assert not np.allclose(encode(params, batch), encode(params, changed))


def test_tiny_overfit_through_the_train_step_with_the_paper_policy():
    # Without dropout (compiles in half the time); the rng still randomises point sampling.
    cfg = dataclasses.replace(
        CFG,
        qformer=dataclasses.replace(CFG.qformer, dropout=0.0),
        t5=dataclasses.replace(CFG.t5, dropout_rate=0.0),
    )
    graphdef, params, model_state = split_model(cfg.create(nnx.Rngs(1)))
    trainable = functools.partial(freeze.trainable_mask, policy="paper")
    opt_cfg = OptimizerConfig(
        peak_lr=3e-2, init_lr=3e-2, warmup_steps=0, total_steps=100, weight_decay=0.0
    )
    optimizer = make_optimizer(opt_cfg, trainable=trainable)
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        model_state=model_state,
        opt_state=optimizer.init(params),
        nonfinite_streak=jnp.zeros((), jnp.int32),
        nonfinite_total=jnp.zeros((), jnp.int32),
    )
    step = jax.jit(make_train_step(graphdef, optimizer, vla.loss_fn))
    batch, rng = make_batch(), jax.random.key(2)
    losses = []
    for _ in range(20):
        state, metrics = step(state, batch, rng)
        losses.append(float(metrics["loss"]))
    assert np.all(np.isfinite(losses)) and metrics["nonfinite"] == 0
    assert losses[-1] < 0.3 * losses[0], losses  # about 24 -> 3
    mask = trainable(params)
    before, after = jax.tree.leaves(params), jax.tree.leaves(state.params)
    for m, p0, p1 in zip(jax.tree.leaves(mask), before, after, strict=True):
        if m:
            continue
        np.testing.assert_array_equal(np.asarray(p0), np.asarray(p1))
    assert not np.array_equal(
        params["t5"]["shared"]["embedding"][...], state.params["t5"]["shared"]["embedding"][...]
    )


def test_constrained_generation_returns_parseable_boxes():
    graphdef, params, _ = setup()
    batch = dict(make_batch(), mode=np.full(B, decoding.BOX, np.int32))
    vocab = CFG.token_ids()
    for beams in (1, 3):
        fn = vla.make_generate(graphdef, max_len=8, num_beams=beams)
        assert_lowers(fn, params, batch)
        out = fn(params, batch)
        assert out.ids.shape == (B, 8)
        for row in decoding.trim(out, CFG.t5.eos_id):
            box = tokens.ids_to_box(row, vocab).unwrap()
            assert np.all(box[:3] <= box[3:])


def test_decode_answers_stops_at_eos():
    class Tok:
        def decode_batch(self, ids):
            return [" ".join(map(str, row[: list(row).index(1)])) for row in ids]

    out = decoding.Generated(
        jnp.array([[5, 6, 1, 0], [7, 1, 0, 0]]), jnp.array([3, 2]), jnp.zeros(2)
    )
    assert vla.decode_answers(out, Tok()) == ["5 6", "7"]
    with pytest.raises(ValueError, match=r"\[B, L\]"):
        vla.decode_answers(np.zeros(3, np.int32), Tok())


def _paths(tree, mask=None):
    flat = jax.tree_util.tree_leaves_with_path(tree if mask is None else mask)
    return {"/".join(map(str, freeze.path_names(p))): m for p, m in flat}


def test_freeze_policies_mark_the_expected_leaves():
    model = nnx.eval_shape(lambda: CFG.create(nnx.Rngs(0)))
    params = nnx.state(model, nnx.Param)
    paper = _paths(freeze.trainable_mask(params, "paper"))
    for path in ("t5/shared/embedding", "t5/lm_head/kernel", "qformer/proj/kernel",
                 "qformer/query_tokens", "qformer/layers/0/cross_attn/key/kernel",
                 "encoder/backbone/convs/0/kernel", "encoder/proj/kernel"):  # fmt: skip
        assert paper[path] is True, path
    for path in ("t5/encoder/blocks/0/attn/q/kernel", "t5/encoder/rel_bias/embedding",
                 "t5/decoder/blocks/1/mlp/wo/kernel", "t5/decoder/final_norm/scale"):  # fmt: skip
        assert paper[path] is False, path
    assert sorted(p for p, m in paper.items() if m and p.startswith("t5/")) == [
        "t5/lm_head/kernel", "t5/shared/embedding",
    ]  # fmt: skip
    assert all(m for p, m in paper.items() if not p.startswith("t5/"))
    # The nnx filter selects the same leaves as the mask.
    chosen = nnx.state(model, nnx.All(nnx.Param, freeze.trainable_filter("paper")))
    assert set(_paths(chosen)) == {p for p, m in paper.items() if m}

    no_backbone = _paths(freeze.trainable_mask(model, "paper", train_backbone=False))
    assert no_backbone["encoder/backbone/convs/0/kernel"] is False
    assert no_backbone["encoder/proj/kernel"] is True
    align = _paths(freeze.trainable_mask(params, "embeddings_only_new_tokens"))
    assert sorted(p for p, m in align.items() if m) == ["t5/lm_head/kernel", "t5/shared/embedding"]
    assert all(_paths(freeze.trainable_mask(params, "all")).values())
    with pytest.raises(ValueError, match="unknown freezing policy 'papr'"):
        freeze.trainable_mask(params, "papr")
    with pytest.raises(ValueError, match="t5/shared/embedding"):
        freeze.trainable_mask(nnx.state(model.qformer, nnx.Param), "paper")


def test_masked_optax_step_leaves_frozen_params_bit_identical():
    _, state, _ = setup()
    params = nnx.state(state, nnx.Param)
    grads = jax.tree.map(jnp.ones_like, params)

    def step(tx, labels):
        tx = optax.multi_transform({"train": tx, "freeze": optax.set_to_zero()}, labels)

        @jax.jit
        def apply(params, grads):
            updates, _ = tx.update(grads, tx.init(params), params)
            return optax.apply_updates(params, updates)

        return apply(params, grads)

    mask = freeze.trainable_mask(params, "paper")
    labels = jax.tree.map(lambda m: "train" if m else "freeze", mask)
    new = step(optax.adamw(1e-2, weight_decay=0.1), labels)
    leaves = zip(jax.tree.leaves(mask), jax.tree.leaves(params), jax.tree.leaves(new), strict=True)
    for m, p0, p1 in leaves:  # frozen: bit-identical; trained: moved
        assert np.array_equal(np.asarray(p0), np.asarray(p1)) != m

    # Alignment: only the interaction-token rows of the two tables move, weight decay included.
    mask = freeze.trainable_mask(params, "embeddings_only_new_tokens")
    labels = jax.tree.map(lambda m: "train" if m else "freeze", mask)
    ids = freeze.new_token_ids(CFG)
    new = step(
        optax.chain(optax.adamw(1e-2, weight_decay=0.1), freeze.keep_token_rows(ids)), labels
    )
    special = np.zeros(CFG.t5.vocab_size, bool)
    special[ids] = True
    emb0, emb1 = (np.asarray(p["t5"]["shared"]["embedding"][...]) for p in (params, new))
    head0, head1 = (np.asarray(p["t5"]["lm_head"]["kernel"][...]) for p in (params, new))
    np.testing.assert_array_equal(emb0[~special], emb1[~special])
    np.testing.assert_array_equal(head0[:, ~special], head1[:, ~special])
    assert np.all(emb0[special] != emb1[special]) and np.all(head0[:, special] != head1[:, special])
    with pytest.raises(ValueError, match=r"token_ids must lie in \[0, 1100\)"):
        freeze.mask_token_rows(grads, [CFG.t5.vocab_size])


@pytest.mark.parametrize("recon", [False, True], ids=["plain", "recon"])
def test_loss_and_grad_lower_for_cpu_and_tpu(recon):
    from vla3d_jax.models.scene_recon import SceneReconConfig

    cfg = dataclasses.replace(CFG, recon=SceneReconConfig(weight=1.0, bins=4, width=16))
    cfg = cfg if recon else CFG
    model = nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))
    graphdef, params = nnx.split(model)

    def loss_and_grad(params, batch, rng):
        def loss(params):
            return vla.loss_fn(nnx.merge(graphdef, params), batch, rng)

        return jax.value_and_grad(loss, has_aux=True)(params)

    rng = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    assert_lowers(loss_and_grad, params, cfg.inputs_spec(B, LP, LA), rng)
