"""Mesh, batch and parameter sharding on 8 fake CPU devices, and multi-host start-up parsing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.sharding import PartitionSpec as P

from vla3d_jax import sharding
from vla3d_jax.sharding import MeshConfig
from vla3d_jax.testing import assert_lowers


@pytest.mark.parametrize(
    ("data", "fsdp", "shape"), [(8, 1, (8, 1)), (4, 2, (4, 2)), (2, 4, (2, 4)), (-1, 2, (4, 2))]
)
def test_make_mesh_shapes(data, fsdp, shape):
    mesh = sharding.make_mesh(MeshConfig(data=data, fsdp=fsdp))
    assert mesh.axis_names == ("data", "fsdp")
    assert tuple(mesh.shape.values()) == shape
    assert all(t == jax.sharding.AxisType.Auto for t in mesh.axis_types)


def test_make_mesh_on_a_subset_of_devices():
    mesh = sharding.make_mesh(MeshConfig(fsdp=2), devices=jax.devices()[:4])
    assert dict(mesh.shape) == {"data": 2, "fsdp": 2}


def test_mesh_errors():
    with pytest.raises(ValueError, match=r"= 6 devices, but 8 devices"):
        sharding.make_mesh(MeshConfig(data=3, fsdp=2))
    with pytest.raises(ValueError, match="fsdp=3 does not divide the 8 devices"):
        sharding.make_mesh(MeshConfig(fsdp=3))
    for bad in (dict(data=0), dict(fsdp=0), dict(fsdp_min_size=-1)):
        with pytest.raises(ValueError, match="MeshConfig"):
            MeshConfig(**bad)


def test_devices_mesh_takes_the_first_devices_or_all():
    n = len(jax.devices())
    assert sharding.devices_mesh(1) is None  # one device: nothing to split
    mesh = sharding.devices_mesh(4)
    assert mesh.size == 4 and list(mesh.devices.flat) == jax.devices()[:4]
    assert sharding.devices_mesh(0).size == n
    for bad in (-1, n + 1):
        with pytest.raises(ValueError, match=f"visible devices, got {bad}"):
            sharding.devices_mesh(bad)


def test_shard_batch_splits_leading_axis_and_mean_matches():
    mesh = sharding.make_mesh(MeshConfig(fsdp=2))
    x = np.random.default_rng(0).normal(size=(16, 3)).astype(np.float32)
    batch = sharding.shard_batch({"x": x}, mesh)
    assert batch["x"].sharding == sharding.batch_sharding(mesh)
    shards = batch["x"].addressable_shards
    assert len(shards) == 8 and {s.data.shape for s in shards} == {(2, 3)}
    mean = jax.jit(lambda b: b["x"].mean(axis=0))(batch)
    np.testing.assert_allclose(mean, x.mean(axis=0), rtol=1e-6)


def test_shard_batch_divisibility_error_names_the_leaf():
    mesh = sharding.make_mesh(MeshConfig())
    with pytest.raises(ValueError, match=r"\['obs'\]\['rgb'\] has shape \(6, 4\).*8 local"):
        sharding.shard_batch({"obs": {"rgb": np.zeros((6, 4))}}, mesh)


def test_param_size_rule():
    mesh = sharding.make_mesh(MeshConfig(data=2, fsdp=4))
    cfg = MeshConfig(fsdp=4, fsdp_min_size=1024)
    shapes = {
        "bias": (512,),  # small: replicated
        "wide": (64, 256),  # largest axis last
        "tall": (256, 64),  # largest axis first
        "square": (64, 64),  # tie: last axis
        "odd_big": (1022, 8),  # largest axis not divisible: next largest that is
        "prime": (99, 33),  # nothing divisible by 4: replicated
    }
    expected = {
        "bias": P(),
        "wide": P(None, "fsdp"),
        "tall": P("fsdp", None),
        "square": P(None, "fsdp"),
        "odd_big": P(None, "fsdp"),
        "prime": P(),
    }
    abstract = {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in shapes.items()}
    specs = {k: s.spec for k, s in sharding.param_shardings(mesh, abstract, cfg).items()}
    assert specs == expected
    # Concrete arrays take the same rule; a mesh without an fsdp axis replicates everything.
    concrete = {k: np.zeros(s, np.float32) for k, s in shapes.items()}
    assert {k: s.spec for k, s in sharding.param_shardings(mesh, concrete, cfg).items()} == specs
    flat = sharding.make_mesh(MeshConfig())
    assert {s.spec for s in jax.tree.leaves(sharding.param_shardings(flat, abstract, cfg))} == {P()}


class _MLP(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.up = nnx.Linear(64, 512, rngs=rngs)
        self.down = nnx.Linear(512, 32, rngs=rngs)

    def __call__(self, x):
        return self.down(nnx.relu(self.up(x)))


def _array(variable):
    (leaf,) = jax.tree.leaves(variable)  # version-proof: no Variable value-access API
    return leaf


def test_init_sharded_parameters_are_born_sharded():
    mesh = sharding.make_mesh(MeshConfig(data=2, fsdp=4))
    cfg = MeshConfig(fsdp=4, fsdp_min_size=4096)
    graphdef, state = sharding.init_sharded(lambda: _MLP(nnx.Rngs(0)), mesh, cfg)
    up = _array(state["up"]["kernel"])
    assert up.sharding.spec == P(None, "fsdp")
    assert {s.data.shape for s in up.addressable_shards} == {(64, 512 // 4)}
    assert _array(state["down"]["kernel"]).sharding.spec == P("fsdp", None)
    assert {s.data.shape for s in _array(state["up"]["bias"]).addressable_shards} == {(512,)}
    # Same values as an eager, unsharded init; and the pair merges back into a working model.
    reference = nnx.state(_MLP(nnx.Rngs(0)))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(reference), strict=True):
        np.testing.assert_array_equal(a, b)
    assert nnx.merge(graphdef, state)(jnp.ones((2, 64))).shape == (2, 32)


def test_jit_once_on_the_host_lays_out_the_same_values_on_the_same_shardings():
    # The path an accelerator mesh takes (initialise on the host's CPU, then place), forced
    # here on the fake CPU devices, against the mesh's own program.
    mesh = sharding.make_mesh(MeshConfig(data=2, fsdp=4))
    cfg = MeshConfig(fsdp=4, fsdp_min_size=4096)

    def init(key):
        return {"params": nnx.state(_MLP(nnx.Rngs(key))), "key": jax.random.split(key)}

    key = jax.random.key(3)
    shapes = jax.eval_shape(init, key)
    shardings = {
        "params": sharding.param_shardings(mesh, shapes["params"], cfg),
        "key": sharding.replicated(mesh),
    }
    on_mesh = sharding.jit_once(init, mesh, shardings, on_host=False)(key)
    via_host = sharding.jit_once(init, mesh, shardings, on_host=True)(key)
    leaves = [jax.tree.leaves(x["params"]) for x in (on_mesh, via_host)]
    for a, b in zip(*leaves, strict=True):
        assert b.sharding == a.sharding and len(b.sharding.device_set) == 8
        shapes_of = [{s.data.shape for s in x.addressable_shards} for x in (a, b)]
        assert shapes_of[0] == shapes_of[1]
        np.testing.assert_array_equal(a, b)
    assert via_host["key"].sharding == on_mesh["key"].sharding
    assert jnp.issubdtype(via_host["key"].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(
        jax.random.key_data(via_host["key"]), jax.random.key_data(on_mesh["key"])
    )


def _sgd_step(params, batch, lr=0.1):
    def loss_fn(p):
        return jnp.mean((batch["x"] @ p["w"] + p["b"] - batch["y"]) ** 2)

    loss, grads = jax.value_and_grad(loss_fn)(params)
    return jax.tree.map(lambda p, g: p - lr * g, params, grads), loss


def test_data_fsdp_train_step_matches_unsharded():
    mesh = sharding.make_mesh(MeshConfig(data=2, fsdp=4))
    cfg = MeshConfig(fsdp=4, fsdp_min_size=1024)
    rng = np.random.default_rng(0)
    params = {"w": rng.normal(size=(64, 128)), "b": rng.normal(size=(128,))}
    batch = {"x": rng.normal(size=(32, 64)), "y": rng.normal(size=(32, 128))}
    params, batch = jax.tree.map(lambda a: a.astype(np.float32), (params, batch))
    expected_params, expected_loss = jax.jit(_sgd_step)(params, batch)

    shardings = sharding.param_shardings(mesh, params, cfg)
    assert shardings["w"].spec == P(None, "fsdp") and shardings["b"].spec == P()
    replicated = jax.sharding.NamedSharding(mesh, P())
    step = jax.jit(_sgd_step, out_shardings=(shardings, replicated), donate_argnums=(0,))
    sharded_params = sharding.shard_params(params, shardings)
    sharded_batch = sharding.shard_batch(batch, mesh)
    assert_lowers(step, sharded_params, sharded_batch)
    new_params, loss = step(sharded_params, sharded_batch)

    np.testing.assert_allclose(loss, expected_loss, rtol=1e-5)
    for k in params:
        np.testing.assert_allclose(new_params[k], expected_params[k], rtol=1e-5, atol=1e-6)
        assert new_params[k].sharding == shardings[k]


def test_detect_cluster_from_environment():
    assert sharding.detect_cluster({}) is None
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4"}
    spec = sharding.detect_cluster({**env, "JAX_PROCESS_ID": "2"})
    assert spec == sharding.ClusterSpec("env", "10.0.0.1:1234", 4, 2)
    assert sharding.detect_cluster({**env, "JAX_NUM_PROCESSES": "1"}) is None
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_STEP_NUM_NODES": "2"}
    assert sharding.detect_cluster({**slurm, "SLURM_NTASKS": "4"}).source == "slurm"
    assert sharding.detect_cluster({**slurm, "SLURM_NTASKS": "1"}) is None
    assert sharding.detect_cluster({"OMPI_COMM_WORLD_SIZE": "2"}).source == "ompi"
    assert sharding.detect_cluster({"TPU_WORKER_HOSTNAMES": "h0,h1"}).source == "tpu"
    assert sharding.detect_cluster({"TPU_WORKER_HOSTNAMES": "h0"}) is None
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='four' is not an integer"):
        sharding.detect_cluster({"JAX_NUM_PROCESSES": "four"})


_LAUNCHER_VARS = (
    "JAX_COORDINATOR_ADDRESS",
    "JAX_NUM_PROCESSES",
    "JAX_PROCESS_ID",
    "SLURM_NTASKS",
    "OMPI_COMM_WORLD_SIZE",
    "TPU_WORKER_HOSTNAMES",
    "TPU_PROCESS_ADDRESSES",
)


def test_init_distributed_single_process_is_a_no_op_and_multi_process_runs_once(monkeypatch):
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    monkeypatch.setattr(sharding, "_initialized", False)
    for var in _LAUNCHER_VARS:
        monkeypatch.delenv(var, raising=False)
    assert sharding.init_distributed() == (0, 1)
    assert calls == []

    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    sharding.init_distributed()
    sharding.init_distributed()  # idempotent
    expected = dict(coordinator_address="10.0.0.1:1234", num_processes=2, process_id=1)
    assert calls == [expected]

    # A GCE TPU pod shows nothing in the environment: force leaves the detection to JAX.
    monkeypatch.setattr(sharding, "_initialized", False)
    for var in _LAUNCHER_VARS:
        monkeypatch.delenv(var, raising=False)
    sharding.init_distributed(force=True)
    assert calls == [expected, {}]
