"""envs_mjx: batched MuJoCo MJX tabletop manipulation tasks with a pure-JAX RGB-D camera."""
