"""Networks: stacked per-agent actors, centralised critic V(s), dynamics f_s, reward f_r, Q critic.

Paper defaults (Sec. 5.1.2): actors 3x32 tanh with a tanh output layer; critic 3x32 tanh with a
linear scalar output; dynamics model 4x128 ReLU, linear output of size S (predicts s' - s); reward
model 3x128 ReLU, linear scalar output. Every size is an argument.

All parameters are plain flax variable dicts. `*_apply` functions infer layer widths from the
parameter shapes, so only the activation (not the sizes) has to be repeated at apply time, and
they broadcast over arbitrary leading batch dims: e.g. s (K, B, S) with a (K, B, N, A).

Shapes: N agents, O (padded) local obs dim, A (padded) action dim, S global state dim.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array
Params = Any  # a flax variable dict {"params": {...}}

ACTIVATIONS: dict[str, Callable[[Array], Array]] = {"tanh": nn.tanh, "relu": nn.relu}

DEFAULT_ACTOR_HIDDEN = (32, 32, 32)
DEFAULT_CRITIC_HIDDEN = (32, 32, 32)
DEFAULT_DYNAMICS_HIDDEN = (128, 128, 128, 128)
DEFAULT_REWARD_HIDDEN = (128, 128, 128)
DEFAULT_Q_HIDDEN = (128, 128, 128)

# Initial log-std of the Gaussian policies: std = exp(-0.5) ~ 0.61 (SpinningUp's default). Actions
# live in [-1, 1] and the tanh means start near 0 (output init scale 0.01), so std 1.0 would put
# ~32% of initial samples outside the action box (clipped by the env, i.e. wasted exploration),
# while std 0.61 puts ~10% there and still explores the whole range.
DEFAULT_INIT_LOG_STD = -0.5


def _activation(name: str | None) -> Callable[[Array], Array]:
    if name is None:
        return lambda x: x
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; expected one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def orthogonal_init(scale: float = 1.0, iterations: int = 60) -> nn.initializers.Initializer:
    """Orthogonal (Haar) initialiser without LAPACK: the polar factor of a Gaussian matrix by
    Newton-Schulz iteration (matmuls only).

    Why not `nn.initializers.orthogonal`: its batched QR runs LAPACK through XLA CPU's
    ParallelBatchMap, and two of those at once (e.g. the layers of vmapped actors initialised
    in one jitted call) deadlocked a 2-core CPU machine: both pool threads waited for sub-tasks
    queued behind each other. The polar factor of a Gaussian matrix is Haar-distributed on the
    Stiefel manifold, like QR's Q.
    """

    def init(key: Array, shape: Sequence[int], dtype: Any = jnp.float32) -> Array:
        rows, cols = int(math.prod(shape[:-1])), int(shape[-1])
        g = jax.random.normal(key, (max(rows, cols), min(rows, cols)), jnp.float32)
        x = g / (jnp.linalg.norm(g) + 1e-12)  # all singular values in (0, 1]

        def step(x, _):  # X <- 1.5 X - 0.5 X X^T X, converges to the polar factor
            return 1.5 * x - 0.5 * x @ (x.T @ x), None

        x, _ = jax.lax.scan(step, x, None, length=iterations)
        q = x if rows >= cols else x.T
        return (scale * q).reshape(shape).astype(dtype)

    return init


def _kernel_init(kind: str, scale: float) -> nn.initializers.Initializer:
    """`scale` is a gain (std multiplier): orthogonal(scale) or lecun_normal scaled by `scale`."""
    if kind == "orthogonal":
        return orthogonal_init(scale)
    if kind == "lecun":
        return nn.initializers.variance_scaling(scale**2, "fan_in", "truncated_normal")
    raise ValueError(f"unknown kernel init {kind!r}; expected 'orthogonal' or 'lecun'")


class MLP(nn.Module):
    """Fully connected net: x (..., D_in) -> (..., out_dim). Zero biases.

    Layers are named `hidden_0 .. hidden_{L-1}` and `out`.

    Attributes:
      hidden: widths of the hidden layers.
      out_dim: output width.
      activation: hidden activation, "tanh" or "relu".
      out_activation: output activation (None = linear, or "tanh" / "relu").
      kernel_init: "orthogonal" or "lecun".
      kernel_init_scale: gain of the hidden layers; None = sqrt(2) for orthogonal (the usual PPO
        choice), 1.0 for lecun.
      out_init_scale: gain of the output layer (0.01 for actors, 1.0 otherwise).
    """

    hidden: Sequence[int]
    out_dim: int
    activation: str = "tanh"
    out_activation: str | None = None
    kernel_init: str = "orthogonal"
    kernel_init_scale: float | None = None
    out_init_scale: float = 1.0

    @nn.compact
    def __call__(self, x: Array) -> Array:
        act = _activation(self.activation)
        scale = self.kernel_init_scale
        if scale is None:
            scale = math.sqrt(2.0) if self.kernel_init == "orthogonal" else 1.0
        for i, width in enumerate(self.hidden):
            x = nn.Dense(
                width,
                kernel_init=_kernel_init(self.kernel_init, scale),
                bias_init=nn.initializers.zeros,
                name=f"hidden_{i}",
            )(x)
            x = act(x)
        x = nn.Dense(
            self.out_dim,
            kernel_init=_kernel_init(self.kernel_init, self.out_init_scale),
            bias_init=nn.initializers.zeros,
            name="out",
        )(x)
        return _activation(self.out_activation)(x)


def mlp_layer_sizes(params: Params) -> tuple[tuple[int, ...], int]:
    """(hidden widths, out_dim) of an `MLP` read from its (possibly stacked) parameters."""
    p = params["params"]
    n_hidden = sum(1 for k in p if k.startswith("hidden_"))
    hidden = tuple(int(p[f"hidden_{i}"]["kernel"].shape[-1]) for i in range(n_hidden))
    return hidden, int(p["out"]["kernel"].shape[-1])


def _module_from_params(params: Params, activation: str, out_activation: str | None) -> MLP:
    hidden, out_dim = mlp_layer_sizes(params)
    return MLP(hidden, out_dim, activation=activation, out_activation=out_activation)


def _in_dim(params: Params) -> int:
    p = params["params"]
    first = "hidden_0" if "hidden_0" in p else "out"
    return int(p[first]["kernel"].shape[-2])


# --------------------------------------------------------------------------------------------
# Actors


class ActorParams(NamedTuple):
    """Parameters of N decentralised Gaussian actors (a pytree).

    Attributes:
      net: flax variables of the mean network; every leaf has leading axis N (one net per agent).
      log_std: (N, A) state-independent log standard deviations.
    """

    net: Params
    log_std: Array


def actor_init(
    key: Array,
    n_agents: int,
    obs_dim: int,
    act_dim: int,
    hidden: Sequence[int] = DEFAULT_ACTOR_HIDDEN,
    *,
    activation: str = "tanh",
    init_log_std: float = DEFAULT_INIT_LOG_STD,
    kernel_init: str = "orthogonal",
    out_init_scale: float = 0.01,
) -> ActorParams:
    """Initialises N actors with their own parameters (vmap over N split keys).

    Returns ActorParams with net leaves of shape (N, ...) and log_std (N, act_dim) filled with
    `init_log_std` (see DEFAULT_INIT_LOG_STD for the choice of -0.5).
    """
    module = MLP(
        tuple(hidden),
        act_dim,
        activation=activation,
        out_activation="tanh",
        kernel_init=kernel_init,
        out_init_scale=out_init_scale,
    )
    keys = jax.random.split(key, n_agents)
    dummy = jnp.zeros((obs_dim,), jnp.float32)
    net = jax.vmap(lambda k: module.init(k, dummy))(keys)
    log_std = jnp.full((n_agents, act_dim), init_log_std, jnp.float32)
    return ActorParams(net=net, log_std=log_std)


def actor_apply(params: ActorParams, obs: Array, *, activation: str = "tanh") -> Array:
    """Means of all N actors in one pass: obs (..., N, O) -> mean (..., N, A) in (-1, 1).

    Agent i's mean depends only on obs[..., i, :] and agent i's parameters.
    """
    n_agents, act_dim = params.log_std.shape
    chex.assert_axis_dimension(obs, -2, n_agents)
    chex.assert_axis_dimension(obs, -1, _in_dim(params.net))
    module = _module_from_params(params.net, activation, "tanh")
    mean = jax.vmap(module.apply, in_axes=(0, -2), out_axes=-2)(params.net, obs)
    chex.assert_shape(mean, (*obs.shape[:-1], act_dim))
    return mean


def actor_log_std(params: ActorParams, fixed_std: bool = False) -> Array:
    """(N, A) log-std; with `fixed_std` it is wrapped in stop_gradient, so it gets zero gradient
    (and Adam then leaves it unchanged: a zero gradient gives a zero update)."""
    return jax.lax.stop_gradient(params.log_std) if fixed_std else params.log_std


def unstack_agent(tree: Any, i: int) -> Any:
    """Agent i's slice of a stacked pytree (leaves with leading axis N)."""
    return jax.tree.map(lambda x: x[i], tree)


# --------------------------------------------------------------------------------------------
# Centralised critic V(s)


def critic_init(
    key: Array,
    state_dim: int,
    hidden: Sequence[int] = DEFAULT_CRITIC_HIDDEN,
    *,
    activation: str = "tanh",
    kernel_init: str = "orthogonal",
) -> Params:
    """Critic V(s): MLP S -> hidden (tanh) -> 1 (linear)."""
    module = MLP(tuple(hidden), 1, activation=activation, kernel_init=kernel_init)
    return module.init(key, jnp.zeros((state_dim,), jnp.float32))


def critic_apply(params: Params, s: Array, *, activation: str = "tanh") -> Array:
    """V(s): s (..., S) -> (...)."""
    chex.assert_axis_dimension(s, -1, _in_dim(params))
    v = _module_from_params(params, activation, None).apply(params, s)[..., 0]
    chex.assert_shape(v, s.shape[:-1])
    return v


# --------------------------------------------------------------------------------------------
# Model-based networks: input concat(s, flatten(a))


class Normalizer(NamedTuple):
    """Affine normaliser (x - mean) / std, arrays broadcastable to x's trailing dims."""

    mean: Array
    std: Array


class ModelStats(NamedTuple):
    """Normalisation constants of a model, passed explicitly (never stored in trainable params).

    Attributes:
      state: normaliser of the state input, mean/std (S,).
      target: normaliser of the output: (S,) for the dynamics delta s' - s, () for a scalar.
    """

    state: Normalizer
    target: Normalizer


def make_model_stats(states: Array, targets: Array, eps: float = 1e-6) -> ModelStats:
    """ModelStats from data: states (..., S), targets (..., D) or (...) for scalar targets.

    Std is floored at `eps` (constant state dims). Stop-gradient'ed.
    """
    s = states.reshape(-1, states.shape[-1])
    vector = targets.ndim == states.ndim
    t = targets.reshape(-1, targets.shape[-1]) if vector else targets.reshape(-1)
    stats = ModelStats(
        state=Normalizer(jnp.mean(s, 0), jnp.maximum(jnp.std(s, 0), eps)),
        target=Normalizer(jnp.mean(t, 0), jnp.maximum(jnp.std(t, 0), eps)),
    )
    return jax.lax.stop_gradient(stats)


def model_input(s: Array, a: Array, state_norm: Normalizer | None = None) -> Array:
    """concat(s, flatten(a)): s (..., S), a (..., N, A) -> (..., S + N*A).

    Leading dims are broadcast against each other (e.g. s (B, S) with a (K, B, N, A)).
    """
    if a.ndim < 2:
        raise ValueError(f"actions must be (..., N, A), got shape {a.shape}")
    if state_norm is not None:
        s = (s - state_norm.mean) / state_norm.std
    a_flat = a.reshape(*a.shape[:-2], a.shape[-2] * a.shape[-1])
    lead = jnp.broadcast_shapes(s.shape[:-1], a_flat.shape[:-1])
    s = jnp.broadcast_to(s, (*lead, s.shape[-1]))
    a_flat = jnp.broadcast_to(a_flat, (*lead, a_flat.shape[-1]))
    return jnp.concatenate([s, a_flat.astype(s.dtype)], axis=-1)


def _model_init(
    key: Array,
    state_dim: int,
    n_agents: int,
    act_dim: int,
    out_dim: int,
    hidden: Sequence[int],
    activation: str,
    kernel_init: str,
) -> Params:
    module = MLP(tuple(hidden), out_dim, activation=activation, kernel_init=kernel_init)
    return module.init(key, jnp.zeros((state_dim + n_agents * act_dim,), jnp.float32))


def _model_apply(
    params: Params, s: Array, a: Array, stats: ModelStats | None, activation: str
) -> Array:
    x = model_input(s, a, None if stats is None else stats.state)
    chex.assert_axis_dimension(x, -1, _in_dim(params))
    return _module_from_params(params, activation, None).apply(params, x)


def dynamics_init(
    key: Array,
    state_dim: int,
    n_agents: int,
    act_dim: int,
    hidden: Sequence[int] = DEFAULT_DYNAMICS_HIDDEN,
    *,
    activation: str = "relu",
    kernel_init: str = "lecun",
) -> Params:
    """Dynamics model f_s: (S + N*A) -> hidden (ReLU) -> S (linear), predicting s' - s.

    Lecun init by default (close to PyTorch's nn.Linear default, which the paper used).
    """
    return _model_init(
        key, state_dim, n_agents, act_dim, state_dim, hidden, activation, kernel_init
    )


def dynamics_apply(
    params: Params,
    s: Array,
    a: Array,
    stats: ModelStats | None = None,
    *,
    activation: str = "relu",
) -> Array:
    """Predicted delta s' - s (un-normalised): s (..., S), a (..., N, A) -> (..., S).

    With `stats`, the net sees the normalised state and predicts the normalised delta
    (delta - target.mean) / target.std; the output is mapped back to raw units. To train in
    normalised units, divide the residual (pred - delta) by stats.target.std.
    """
    y = _model_apply(params, s, a, stats, activation)
    if stats is not None:
        y = y * stats.target.std + stats.target.mean
    chex.assert_axis_dimension(y, -1, s.shape[-1])
    return y


def reward_init(
    key: Array,
    state_dim: int,
    n_agents: int,
    act_dim: int,
    hidden: Sequence[int] = DEFAULT_REWARD_HIDDEN,
    *,
    activation: str = "relu",
    kernel_init: str = "lecun",
) -> Params:
    """Reward model f_r: (S + N*A) -> hidden (ReLU) -> 1 (linear)."""
    return _model_init(key, state_dim, n_agents, act_dim, 1, hidden, activation, kernel_init)


def reward_apply(
    params: Params,
    s: Array,
    a: Array,
    stats: ModelStats | None = None,
    *,
    activation: str = "relu",
) -> Array:
    """Predicted reward (un-normalised): s (..., S), a (..., N, A) -> (...).

    With `stats`, stats.target holds the scalar reward mean/std (shape ()).
    """
    y = _model_apply(params, s, a, stats, activation)[..., 0]
    if stats is not None:
        y = y * stats.target.std + stats.target.mean
    return y


def q_init(
    key: Array,
    state_dim: int,
    n_agents: int,
    act_dim: int,
    hidden: Sequence[int] = DEFAULT_Q_HIDDEN,
    *,
    activation: str = "relu",
    kernel_init: str = "lecun",
) -> Params:
    """Centralised Q critic Q(s, a) for the model-free Q-Shapley baseline.

    The paper gives no architecture for it; we mirror the reward model (3x128 ReLU, linear scalar)
    since it has the same input concat(s, flatten(a)) and a scalar output, so the baseline gets the
    same capacity as the model-based coalition-value path.
    """
    return _model_init(key, state_dim, n_agents, act_dim, 1, hidden, activation, kernel_init)


def q_apply(
    params: Params,
    s: Array,
    a: Array,
    stats: ModelStats | None = None,
    *,
    activation: str = "relu",
) -> Array:
    """Q(s, a): s (..., S), a (..., N, A) -> (...). `stats` as in `reward_apply`."""
    return reward_apply(params, s, a, stats, activation=activation)
