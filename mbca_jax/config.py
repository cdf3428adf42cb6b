"""Training configuration: `TrainConfig`, a frozen record of a run's settings in four groups
(`FIELD_GROUPS`: environment, credit, ppo, run), each field's help in its metadata, and the
checks of each group.

Validation happens before anything is compiled; a bad value raises `ConfigError` naming the
flag and what is allowed (the CLI, `mbca_jax.cli`, turns it into one line and exit status 2).
Building the robot is `envs.build.from_config`, the machine's automatic choices `on_this_machine`,
advice on slow settings `run.sizes.advice`.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

from mbca_jax.credit.semivalues import parse_semivalue, semivalue_p
from mbca_jax.errors import ConfigError
from mbca_jax.kernels import FIT_KERNELS, PALLAS_ROWS
from mbca_jax.learn.ppo import ADV_NORM_SCOPES

__all__ = ["TrainConfig", "ConfigError", "FIELD_GROUPS", "RENAMED", "renamed", "INT32_MAX",
           "check_int32"]  # fmt: skip

# Fields renamed in 0.2 (old name -> new): the old spellings are read, with a warning, from flags
# and run files, and silently from a saved config.json, until the release after.
RENAMED = {"seeds": "num_seeds", "samples": "num_samples", "credit_on_gae": "credit_share_beta"}


def renamed(fields: dict[str, Any], where: str | None = None) -> dict[str, Any]:
    """`fields` with the old names of `RENAMED` replaced by the new ones; `where` (e.g. a run
    file's path) warns once per old name (FutureWarning), None reads them silently. Both
    spellings of one field: ConfigError."""
    out = dict(fields)
    for old, new in RENAMED.items():
        if old not in out:
            continue
        if new in out:
            raise ConfigError("--" + new.replace("_", "-"), f"{where}: both {old} and {new}")
        if where is not None:
            warnings.warn(f"{where}: {old} is now {new} (the old name goes in the next release)",
                          FutureWarning, stacklevel=2)  # fmt: skip
        out[new] = out.pop(old)
    return out


CREDITS = ("model", "q", "shared")
DEFAULT_ACTIONS = ("zeros", "mean")
CREDIT_TRACES = ("grand", "shared")
CREDIT_TERMINATIONS = ("observed", "model")
CREDIT_GRANDS = ("model", "observed")
CREDIT_BOOTSTRAPS = ("value", "none")
# the control arms of --credit-share-beta's φ
CREDIT_CONTROLS = ("none", "ctrl-cost", "noise", "oracle")
BODY_OBS = ("task", "on", "off")  # --body-obs: the robot's own, or forced on / off


def _field(default: Any, help: str) -> Any:
    """A TrainConfig field: its default, and its help (the flag's --help, docs/GUIDE.md's table)
    in the field's metadata, the one place an option is described."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (paper defaults where the paper gives them)."""

    # Environment
    env: str = _field(
        "halfcheetah",
        "robot: halfcheetah, ant, swimmer, hopper, walker2d, reacher, humanoid or humanoidstandup",
    )
    partition: str | tuple[tuple[str, ...], ...] | None = _field(
        None,
        "agents: a preset (halfcheetah 6x1|2x3, ant 8x1|4x2|2x4|2x4d, swimmer 2x1, hopper 3x1, "
        "walker2d 6x1|2x3, reacher 2x1, humanoid and humanoidstandup 17x1 or 9|8), or joint "
        "names per"
        " agent as "
        '\'a,b;c,d\' or JSON [["a","b"],["c","d"]] (default: one agent per joint)',
    )
    obs_depth: int = _field(
        1, "an agent observes the qpos of joints within this many hops in the kinematic tree"
    )
    root_obs: bool = _field(
        True, "give every agent the root's state (height, orientation, velocities)"
    )
    contact_forces: bool = _field(
        False, "add each agent's bodies' external contact forces to its observation"
    )
    body_obs: str = _field(
        "task",
        "Gymnasium's body quantities (cinert, cvel, qfrc_actuator, cfrc_ext) in the global "
        "state and each agent's own in its observation: task (the robot's own: on for Humanoid "
        "and HumanoidStandup, as Gymnasium's), on or off",
    )
    episode_length: int = _field(
        0, "steps before an episode is truncated; 0 = the task's own (1000; Reacher 50)"
    )
    solver_iterations: int = _field(
        0,
        "MJX Newton solver iterations; 0 = the robot's own: 2 (HalfCheetah, Swimmer, Hopper, "
        "Reacher), "
        "4 (Ant, Walker2d, Humanoid) or 8 (HumanoidStandup) (docs/GUIDE.md, "
        "Physics settings)",
    )
    ls_iterations: int = _field(4, "MJX line-search iterations")
    physics_impl: str = _field(
        "auto",
        "the MJX implementation the robots step on: jax (MJX's JAX, any device), warp "
        "(MJX-Warp, MuJoCo Warp's kernels on an NVIDIA GPU or the CPU; needs pip install -e "
        '".[warp]") or auto (warp for HalfCheetah and Ant on a single GPU with warp-lang '
        "installed, else jax; docs/GUIDE.md, Physics implementations)",
    )
    ctrl_cost_scale: float = _field(
        1.0,
        "multiply the task's control-cost weight (HalfCheetah 0.1, Ant 0.5, Swimmer 1e-4, "
        "Hopper and Walker2d 1e-3, Reacher 1, Humanoid and HumanoidStandup 0.1 on the controls) by "
        "this; 1 = the task"
        " as published, 0 = no control cost (a diagnostic: it changes the reward, so returns are "
        "not comparable with published ones)",
    )
    # Credit assignment (the paper's method: defaults; options beyond it: credit_extensions)
    credit: str = _field(
        "model",
        "model: semivalues of a learned one-step model (MB-*); q: semivalues of a Q critic "
        "(Q-Shapley); shared: one GAE advantage for all agents (MAPPO)",
    )
    semivalue: str = _field(
        "shapley",
        "shapley | banzhaf | loo | size-K (all weight on coalitions of size K) | p_0,...,p_(n-1):"
        " your own coalition-size distribution (n numbers >= 0 summing to 1)",
    )
    num_samples: int = _field(
        1, "coalitions sampled per agent and state; 0 = exact (all 2^n coalitions)"
    )
    credit_chunk: int = _field(
        0, "evaluate coalition values this many states at a time (0 = all; bounds memory)"
    )
    default_action: str = _field(
        "zeros",
        "what agents outside a coalition do in v(C): zeros (the paper) or mean (each policy's "
        "mean action at that state, so credit measures a deviation from the policy rather than "
        "from standing still; model and q credit only)",
    )
    credit_horizon: int = _field(
        1,
        "model steps in a coalition's value: 1 is the paper's f_r(s, ã) + γ V(s + f_s(s, ã)); H >"
        " 1 rolls the model on H-1 more steps with every agent's recorded actions, Σ γ^k r̂_k + "
        "γ^H V(ŝ_H), cut at episode ends (model credit only)",
    )
    credit_lambda: float = _field(
        0.0,
        "beyond the paper: add the observed λ-trace γλ A^λ_{t+1} (GAE with this λ, cut at episode"
        " ends) to the grand coalition's value v(N), so v(N) becomes a λ-return while other "
        "coalitions keep the model's value; each agent's credit gains p_(n-1) times the trace "
        "(Shapley: 1/n of it). 0 = the paper's one-step value (model and q credit)",
    )
    credit_trace: str = _field(
        "grand",
        "with --credit-lambda > 0, how the trace is shared out: grand (it is part of v(N), so "
        "agent i gets p_(n-1) of it: all of it under leave-one-out, 1/n under Shapley, 1/2^(n-1) "
        "under Banzhaf) or shared (every agent gets all of it, as MAPPO shares its advantage: "
        "semivalue credit for step t, shared credit for what follows)",
    )
    credit_termination: str = _field(
        "observed",
        "beyond the paper: where v(C)'s bootstrap γ V(s') is cut at an episode's end. observed: "
        "where the recorded step ended it, the same for every coalition, so no agent is credited "
        "for a fall; model: where the coalition's own predicted next state s + f_s(s, ã) breaks "
        "the task's health rule (Ant: torso height out of range), so the agents whose actions "
        "make the model predict a fall lose its future value (model credit, horizon 1; a no-op on"
        " tasks that never end early)",
    )
    credit_grand: str = _field(
        "model",
        "beyond the paper: the grand coalition's value v(N). model: the model's f_r + γV(s + f_s)"
        " at the taken actions (Q's Q(s, a) for --credit q), as in the paper; observed: the "
        "λ-return the critic regresses on (--gae-lambda), while every other coalition keeps the "
        "model's (or Q's) value, so leave-one-out credit is G^λ - v(N \\ i), the shared return "
        "minus a baseline free of agent i's action",
    )
    credit_bootstrap: str = _field(
        "value",
        "beyond the paper: v(C)'s bootstrap. value: f_r(s, ã) + γ V(s + f_s(s, ã)), the paper's; "
        "none: f_r(s, ã) alone, the one-step reward part, which tracks the simulator's credit far"
        " better than the full value does (experiments/RESULTS.md, Credit fidelity) but sees one "
        "step only: meant for --credit-share-beta, where GAE carries the future (model credit, "
        "horizon 1, termination observed)",
    )
    credit_share_beta: float = _field(
        0.0,
        "beyond the paper: β > 0 makes each agent's advantage MAPPO's shared GAE advantage plus β"
        " times its semivalue relative to the team's mean, A^GAE + β (φ_i - mean_j φ_j): the team"
        " keeps MAPPO's advantage and the semivalue only shares it out (the second term sums to 0"
        " over the agents). 0 = the semivalue φ_i itself, the paper's (model and q credit, "
        "--credit-lambda 0)",
    )
    credit_control: str = _field(
        "none",
        "a control arm for --credit-share-beta B (what the learned model's credit adds): ctrl-cost "
        "replaces the semivalue φ_i by the agent's own control cost c_i = -w Σ a_i² (the task's "
        "weight w, the applied actions; no model is fitted), so A_i = A^GAE + B (c_i - mean_j "
        "c_j), a model-free shaping; noise keeps the model's φ but permutes it across the batch's"
        " states (each agent's φ of another state: its size, no information about this state); "
        "oracle values every coalition by the simulator's own step from the recorded state, v(C) "
        "= r(s, ã) (+ γ V(s'(ã)) with --credit-bootstrap value): what a perfect model would give,"
        " at one env step per coalition and state. none = φ itself",
    )
    model_lr: float = _field(0.001, "dynamics/reward/Q model Adam learning rate (paper: 1e-3)")
    model_epochs: int = _field(
        4,
        "f_s/f_r fitting epochs per iteration (the Q critic takes the critic's --critic-epochs x "
        "--num-minibatches)",
    )
    model_minibatch_size: int = _field(64, "f_s/f_r fitting minibatch size (paper: 64)")
    dynamics_hidden: tuple[int, ...] = _field(
        (128, 128, 128, 128), "dynamics model hidden sizes (paper: 128,128,128,128)"
    )
    reward_hidden: tuple[int, ...] = _field(
        (128, 128, 128), "reward model hidden sizes (paper: 128,128,128)"
    )
    q_hidden: tuple[int, ...] = _field((128, 128, 128), "Q critic hidden sizes")
    # PPO, critic and networks
    gamma: float = _field(0.99, "discount factor")
    gae_lambda: float = _field(0.95, "GAE lambda (MAPPO advantages and critic targets)")
    clip_eps: float = _field(0.2, "PPO clipping epsilon")
    ppo_epochs: int = _field(4, "PPO epochs over each iteration's data")
    num_minibatches: int = _field(
        0,
        "PPO and critic minibatches per epoch; 0 = auto: about 64 transitions each, 4 to 32 "
        "minibatches (a divisor of num_envs x rollout_length): 16 at the CPU default, 32 at 4096 "
        "envs x 16 steps",
    )
    entropy_coef: float = _field(0.0, "entropy bonus coefficient")
    actor_lr: float = _field(0.0003, "actor Adam learning rate (paper: 3e-4)")
    critic_lr: float = _field(0.001, "critic Adam learning rate (paper: 1e-3)")
    critic_epochs: int = _field(4, "critic regression epochs per iteration")
    max_grad_norm: float = _field(0.5, "global gradient-norm clip of actor and critic updates")
    init_log_std: float = _field(-0.5, "initial log standard deviation of the Gaussian policies")
    fixed_std: bool = _field(
        False, "keep the policies' standard deviation fixed at exp(init_log_std)"
    )
    obs_norm: bool = _field(True, "normalise observations with running mean/variance")
    adv_norm: bool = _field(
        True, "normalise each agent's advantages (zero mean, unit std) per iteration"
    )
    adv_norm_scope: str = _field(
        "agent",
        "beyond the paper: with advantage normalisation, agent: each agent's advantages get unit "
        "std of their own; team: every agent's are centred and divided by one std (the root mean "
        "of the agents' variances), so an agent whose semivalue is small keeps small updates (the"
        " same as agent for MAPPO's shared advantage)",
    )
    value_norm: bool = _field(
        False,
        "beyond the paper: the critic predicts the λ-return normalised by its running mean/std "
        "(as MAPPO implementations' value normalisation), its loss in those units; V(s) is mapped"
        " back to raw returns wherever it is used (GAE, model credit)",
    )
    actor_warmup_iterations: int = _field(
        0,
        "iterations at the start that fit only the model and critic (the actors act but are not "
        "updated)",
    )
    fit_kernels: str = _field(
        "auto",
        "how each optimizer step of the actors' PPO and the critic's regression runs: xla (XLA's "
        "kernels, dozens per step), pallas (three Pallas kernels each, "
        "mbca_jax/kernels/actor_step.py and critic_step.py: the same arithmetic in fewer, "
        "faster steps on a GPU (benchmarks/README.md); one device only; on a CPU in Pallas' "
        "interpret mode, slow) or auto "
        "(pallas where one GPU is visible and PPO minibatches are a multiple of 16 transitions, "
        "else xla)",
    )
    actor_hidden: tuple[int, ...] = _field(
        (32, 32, 32), "actor hidden layer sizes, comma-separated (paper: 32,32,32)"
    )
    critic_hidden: tuple[int, ...] = _field(
        (32, 32, 32), "critic hidden layer sizes (paper: 32,32,32)"
    )
    # Scale and output
    num_seeds: int = _field(2, "independent seeds trained together (vmapped) in one program")
    seed: int = _field(0, "base random seed")
    num_envs: int = _field(64, "parallel environments per seed")
    rollout_length: int = _field(16, "env steps collected per environment per iteration")
    total_steps: int = _field(
        409600, "env steps per seed to train for (rounded up to whole chunks)"
    )
    iterations_per_chunk: int = _field(
        5, "iterations per jitted lax.scan chunk; one log line and checkpoint per chunk"
    )
    out: str | None = _field(
        None,
        "output directory (config.json, metrics.jsonl, checkpoints/, actors.msgpack); default "
        "runs/<env>-<credit>-<semivalue>-<time>",
    )
    checkpoint_every: int = _field(1, "chunks between checkpoints")
    keep_checkpoints: int = _field(2, "checkpoints kept on disk")

    # -- derived ----------------------------------------------------------------------------
    @property
    def credit_base(self):
        """The credit's base type (`credit_extensions.Paper | Q | Shared`): what the rest of the
        package asks about the credit, instead of comparing `credit` strings."""
        from mbca_jax.credit.extensions import base_of

        return base_of(self.credit)

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.rollout_length

    @property
    def num_chunks(self) -> int:
        per_chunk = self.steps_per_iteration * self.iterations_per_chunk
        return max(1, -(-self.total_steps // per_chunk))

    @property
    def num_iterations(self) -> int:
        return self.num_chunks * self.iterations_per_chunk

    @property
    def model_minibatches(self) -> int:
        return max(1, self.steps_per_iteration // self.model_minibatch_size)

    @property
    def model_fit_schedule(self) -> tuple[int, int]:
        """(epochs, minibatches per epoch) of the credit's learned function each iteration:
        f_s and f_r take `model_epochs` passes in minibatches of `model_minibatch_size`; the Q
        critic of `credit="q"` takes the critic's own schedule (`critic_epochs` x
        `ppo_minibatches`), so the model-free baseline gets as many optimizer steps as V."""
        return self.credit_base.fit_schedule(self)

    @property
    def ppo_minibatches(self) -> int:
        """PPO and critic minibatches per epoch: `num_minibatches`, or for 0 (auto) about 64
        transitions each, between 4 and 32 minibatches, as the largest divisor of the batch
        B = num_envs * rollout_length not above that (why: experiments/RESULTS.md, "PPO
        minibatch count")."""
        if self.num_minibatches:
            return self.num_minibatches
        b = self.steps_per_iteration
        return largest_divisor_at_most(b, min(32, max(4, b // 64)))

    @property
    def ppo_minibatch_size(self) -> int:
        """Transitions per PPO (and critic) minibatch."""
        return self.steps_per_iteration // self.ppo_minibatches

    def coalition_values_per_state(self, n_agents: int) -> int:
        """Coalitions valued per state by the credit pass: 2^n exact, 2·n·M sampled, 0 shared."""
        if not self.credit_base.values_coalitions:
            return 0
        return 2**n_agents if self.num_samples == 0 else 2 * n_agents * self.num_samples

    @property
    def credit_pass_states(self) -> int:
        """States of one seed valued in one credit pass: `credit_chunk`, or the whole batch."""
        return self.credit_chunk or self.steps_per_iteration

    @property
    def credit_width(self) -> int:
        """The widest hidden layer of the credit's learned functions (0 for none)."""
        return max(self.credit_base.learned_hidden(self), default=0)

    def on_this_machine(self) -> TrainConfig:
        """The config with its machine-dependent automatic fields decided for JAX's default
        backend and visible devices: `fit_kernels="auto"` (`kernels.resolve`: pallas on a single
        GPU) and `physics_impl="auto"` (`envs.physics_auto`: warp for the robots measured on it,
        on a single GPU with warp-lang); self where neither is "auto"."""
        if self.fit_kernels != "auto" and self.physics_impl != "auto":
            return self
        import jax

        from mbca_jax import kernels
        from mbca_jax.envs import canonical_name, physics_auto

        backend, count = jax.default_backend(), jax.device_count()
        cfg = kernels.resolve(self, backend, count)
        if cfg.physics_impl == "auto":
            impl = physics_auto(canonical_name(cfg.env), backend, count)
            cfg = dataclasses.replace(cfg, physics_impl=impl)
        return cfg

    def resolved(self) -> TrainConfig:
        """The config as it runs, every automatic field (0 or "auto") replaced by what it stands
        for: `on_this_machine`'s (fit kernels, physics), `solver_iterations` by the robot's own
        (`envs.SOLVER_DEFAULTS`), `episode_length` by the task's, `num_minibatches` by
        `ppo_minibatches`; so a saved config (the runner's config.json, run_figure.py's
        records) names its kernels, physics, episodes and PPO batch whatever the defaults
        become."""
        from mbca_jax.envs import solver_defaults, task_spec

        cfg = self.on_this_machine()
        if cfg.solver_iterations and cfg.num_minibatches and cfg.episode_length:
            return cfg
        its = cfg.solver_iterations or solver_defaults(cfg.env)["solver_iterations"]
        steps = cfg.episode_length or task_spec(cfg.env).episode_length
        return dataclasses.replace(
            cfg, solver_iterations=its, episode_length=steps, num_minibatches=cfg.ppo_minibatches
        )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        d = renamed(d)
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError("--resume", f"config.json has unknown fields {unknown}")
        d = dict(d)
        for k in ("actor_hidden", "critic_hidden", "dynamics_hidden", "reward_hidden", "q_hidden"):
            if k in d:
                d[k] = tuple(d[k])
        if isinstance(d.get("partition"), list):
            d["partition"] = tuple(tuple(g) for g in d["partition"])
        return cls(**d)

    # -- validation -------------------------------------------------------------------------
    def validate_fields(self) -> TrainConfig:
        """Checks every field, each group (`FIELD_GROUPS`) its own, without the robot; raises
        ConfigError naming the flag. Returns self."""
        for check in _FIELD_CHECKS.values():
            check(self)
        return self

    def validate(self, env: Any = None) -> TrainConfig:
        """`validate_fields`, then what depends on the robot: against `env` if given, else
        against the robot it builds. Returns self."""
        self.validate_fields()
        if env is None:
            from mbca_jax.envs.build import from_config

            env = from_config(self)
        _check_robot(self, env)
        return self

    def checked_env(self):
        """Validates everything and returns the robot (`envs.from_config`), built once for
        both."""
        from mbca_jax.envs.build import from_config

        env = from_config(self.validate_fields())
        _check_robot(self, env)
        return env

    def group(self, name: str) -> dict[str, Any]:
        """The fields of one group of `FIELD_GROUPS` (environment, credit, ppo, run) as a dict."""
        return {f: getattr(self, f) for f in FIELD_GROUPS[name]}


# -- the groups of fields, each with its own checks ----------------------------------------------
FIELD_GROUPS: dict[str, tuple[str, ...]] = {
    "environment": (
        "env", "partition", "obs_depth", "root_obs", "contact_forces", "body_obs",
        "episode_length",
        "solver_iterations", "ls_iterations", "physics_impl", "ctrl_cost_scale",
    ),
    "credit": (
        "credit", "semivalue", "num_samples", "credit_chunk", "default_action", "credit_horizon",
        "credit_lambda", "credit_trace", "credit_termination", "credit_grand", "credit_bootstrap",
        "credit_share_beta", "credit_control",
        "model_lr", "model_epochs", "model_minibatch_size", "dynamics_hidden", "reward_hidden",
        "q_hidden",
    ),
    "ppo": (
        "gamma", "gae_lambda", "clip_eps", "ppo_epochs", "num_minibatches", "entropy_coef",
        "actor_lr", "critic_lr", "critic_epochs", "max_grad_norm", "init_log_std", "fixed_std",
        "obs_norm", "adv_norm", "adv_norm_scope", "value_norm", "actor_warmup_iterations",
        "fit_kernels", "actor_hidden", "critic_hidden",
    ),
    "run": (
        "num_seeds", "seed", "num_envs", "rollout_length", "total_steps", "iterations_per_chunk",
        "out", "checkpoint_every", "keep_checkpoints",
    ),
}  # fmt: skip


def _positive_ints(values: dict[str, Any]) -> None:
    for flag, v in values.items():
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(flag, f"must be a positive integer, got {v!r}")


def _one_of(flag: str, value: str, allowed: tuple[str, ...], what: str = "") -> None:
    if value not in allowed:
        raise ConfigError(flag, f"unknown {what}{value!r}; allowed: {', '.join(allowed)}")


def _hidden_sizes(values: dict[str, Any]) -> None:
    for flag, h in values.items():
        if not h or any((not isinstance(x, int)) or x < 1 for x in h):
            raise ConfigError(flag, f"must be a non-empty list of positive integers, got {h!r}")


def _check_environment(c: TrainConfig) -> None:
    from mbca_jax.envs import ENVS, PHYSICS_CHOICES, canonical_name, physics_missing

    try:
        canonical_name(c.env)
    except ValueError:
        raise ConfigError("--env", f"unknown env {c.env!r}; allowed: {', '.join(ENVS)}") from None
    _one_of("--physics-impl", c.physics_impl, PHYSICS_CHOICES, "physics implementation ")
    _one_of("--body-obs", c.body_obs, BODY_OBS)
    missing = physics_missing(c.physics_impl)  # e.g. warp without warp-lang: the install line
    if missing is not None:
        raise ConfigError("--physics-impl", missing)
    _positive_ints({"--ls-iterations": c.ls_iterations})
    n = c.episode_length
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise ConfigError(
            "--episode-length", f"must be 0 (the task's) or a positive integer, got {n!r}"
        )
    its = c.solver_iterations
    if not isinstance(its, int) or isinstance(its, bool) or its < 0:
        raise ConfigError(
            "--solver-iterations", f"must be 0 (the robot's) or a positive integer, got {its!r}"
        )
    x = c.ctrl_cost_scale
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not 0 <= x < float("inf"):
        raise ConfigError("--ctrl-cost-scale", f"must be a finite number >= 0, got {x!r}")
    if c.obs_depth < 0:
        raise ConfigError("--obs-depth", f"must be >= 0, got {c.obs_depth}")


def _check_run(c: TrainConfig) -> None:
    _positive_ints(
        {
            "--num-envs": c.num_envs,
            "--rollout-length": c.rollout_length,
            "--total-steps": c.total_steps,
            "--num-seeds": c.num_seeds,
            "--iterations-per-chunk": c.iterations_per_chunk,
            "--checkpoint-every": c.checkpoint_every,
            "--keep-checkpoints": c.keep_checkpoints,
        }
    )


def _check_ppo(c: TrainConfig) -> None:
    _positive_ints({"--ppo-epochs": c.ppo_epochs, "--critic-epochs": c.critic_epochs})
    m = c.num_minibatches
    if not isinstance(m, int) or isinstance(m, bool) or m < 0:
        raise ConfigError("--num-minibatches", f"must be 0 (auto) or a positive integer, got {m!r}")
    if c.actor_warmup_iterations < 0:
        raise ConfigError(
            "--actor-warmup-iterations", f"must be >= 0, got {c.actor_warmup_iterations}"
        )
    batch = c.steps_per_iteration
    if batch % c.ppo_minibatches:
        raise ConfigError(
            "--num-minibatches",
            f"num_envs * rollout_length = {batch} is not divisible by {c.num_minibatches}",
        )
    for flag, v in {"--gamma": c.gamma, "--gae-lambda": c.gae_lambda}.items():
        if not 0.0 <= v <= 1.0:
            raise ConfigError(flag, f"must lie in [0, 1], got {v}")
    if not 0.0 < c.clip_eps < 1.0:
        raise ConfigError("--clip-eps", f"must lie in (0, 1), got {c.clip_eps}")
    for flag, v in {
        "--actor-lr": c.actor_lr,
        "--critic-lr": c.critic_lr,
        "--max-grad-norm": c.max_grad_norm,
    }.items():
        if not (v > 0.0 and v < float("inf")):
            raise ConfigError(flag, f"must be a positive finite number, got {v}")
    if c.entropy_coef < 0:
        raise ConfigError("--entropy-coef", f"must be >= 0, got {c.entropy_coef}")
    _one_of("--adv-norm-scope", c.adv_norm_scope, ADV_NORM_SCOPES)
    if c.adv_norm_scope != "agent" and not c.adv_norm:
        raise ConfigError(
            "--adv-norm-scope", "only means something with advantage normalisation on"
        )
    _hidden_sizes({"--actor-hidden": c.actor_hidden, "--critic-hidden": c.critic_hidden})
    _one_of("--fit-kernels", c.fit_kernels, FIT_KERNELS)
    if c.fit_kernels == "pallas" and c.ppo_minibatch_size % PALLAS_ROWS:
        raise ConfigError(
            "--fit-kernels",
            f"pallas needs PPO minibatches of a multiple of {PALLAS_ROWS} transitions, got "
            f"{c.ppo_minibatch_size} ({batch} / {c.ppo_minibatches} minibatches)",
        )


def _check_credit_options(c: TrainConfig) -> None:
    """The options beyond the paper: each field's own values here, and which credit and other
    options each goes with in its extension's `check` (`credit_extensions.from_config`)."""
    from mbca_jax.credit import extensions as credit_extensions

    _one_of("--default-action", c.default_action, DEFAULT_ACTIONS, "default action ")
    if not isinstance(c.credit_horizon, int) or c.credit_horizon < 1:
        raise ConfigError(
            "--credit-horizon", f"must be a positive integer, got {c.credit_horizon!r}"
        )
    if not 0.0 <= c.credit_lambda <= 1.0:
        raise ConfigError("--credit-lambda", f"must be in [0, 1], got {c.credit_lambda!r}")
    _one_of("--credit-trace", c.credit_trace, CREDIT_TRACES)
    if c.credit_trace != "grand" and c.credit_lambda == 0:
        raise ConfigError("--credit-trace", "only means something with --credit-lambda > 0")
    _one_of("--credit-termination", c.credit_termination, CREDIT_TERMINATIONS)
    _one_of("--credit-grand", c.credit_grand, CREDIT_GRANDS)
    _one_of("--credit-bootstrap", c.credit_bootstrap, CREDIT_BOOTSTRAPS)
    if not (
        isinstance(c.credit_share_beta, int | float) and 0.0 <= c.credit_share_beta < float("inf")
    ):
        raise ConfigError(
            "--credit-share-beta", f"must be a finite number >= 0, got {c.credit_share_beta!r}"
        )
    _one_of("--credit-control", c.credit_control, CREDIT_CONTROLS, "control ")
    credit_extensions.from_config(c)  # each extension against the credit and the others
    if c.credit_horizon > c.rollout_length:
        raise ConfigError(
            "--credit-horizon",
            f"{c.credit_horizon} is longer than --rollout-length {c.rollout_length}",
        )


def _check_credit(c: TrainConfig) -> None:
    _one_of("--credit", c.credit, CREDITS, "credit ")
    parse_semivalue(c.semivalue)
    if not isinstance(c.num_samples, int) or c.num_samples < 0:
        raise ConfigError(
            "--num-samples", f"must be 0 (exact) or a positive integer, got {c.num_samples!r}"
        )
    _check_credit_options(c)
    _positive_ints(
        {"--model-epochs": c.model_epochs, "--model-minibatch-size": c.model_minibatch_size}
    )
    if c.credit_chunk < 0:
        raise ConfigError("--credit-chunk", f"must be >= 0, got {c.credit_chunk}")
    batch = c.steps_per_iteration
    if c.credit_chunk and batch % c.credit_chunk:
        raise ConfigError(
            "--credit-chunk",
            f"num_envs * rollout_length = {batch} is not divisible by {c.credit_chunk}",
        )
    fits = c.credit_base.fits_model  # MAPPO and Q fit no f_s, f_r
    if fits and c.model_minibatch_size > batch:
        raise ConfigError(
            "--model-minibatch-size",
            f"{c.model_minibatch_size} exceeds the batch of {batch} transitions per iteration",
        )
    if fits and batch % c.model_minibatches:
        fits = [s for s in range(1, batch + 1) if batch % s == 0]
        near = min(fits, key=lambda s: (abs(s - c.model_minibatch_size), s))
        raise ConfigError(
            "--model-minibatch-size",
            f"num_envs * rollout_length = {batch} does not split into {batch} // "
            f"{c.model_minibatch_size} = {c.model_minibatches} equal minibatches; "
            f"use e.g. {near}",
        )
    if not (c.model_lr > 0.0 and c.model_lr < float("inf")):
        raise ConfigError("--model-lr", f"must be a positive finite number, got {c.model_lr}")
    _hidden_sizes(
        {
            "--dynamics-hidden": c.dynamics_hidden,
            "--reward-hidden": c.reward_hidden,
            "--q-hidden": c.q_hidden,
        }
    )


def _check_robot(c: TrainConfig, env: Any) -> None:
    """What depends on the robot: the semivalue's size against its number of agents, and the
    arrays' sizes against int32 indexing (`check_int32`)."""
    n = env.n_agents
    kind, arg = parse_semivalue(c.semivalue)
    if kind == "p":
        try:
            semivalue_p(c.semivalue, n)
        except ValueError as e:
            raise ConfigError("--semivalue", f"{e} ({n} agents)") from None
    elif kind == "size" and not 0 <= arg <= n - 1:
        raise ConfigError(
            "--semivalue", f"size-K needs 0 <= K <= n_agents - 1 = {n - 1} for this partition"
        )
    if c.num_samples == 0 and n > 12 and c.credit_base.values_coalitions:
        raise ConfigError(
            "--num-samples", f"exact enumeration (0) of 2^{n} coalitions is too costly; use M >= 1"
        )
    check_int32(c, n, env.obs_dim)


# The run group first: the other groups' checks read its batch size.
_FIELD_CHECKS = {
    "run": _check_run,
    "environment": _check_environment,
    "credit": _check_credit,
    "ppo": _check_ppo,
}


def largest_divisor_at_most(b: int, n: int) -> int:
    """The largest divisor of `b` that is <= `n` (n >= 1)."""
    while b % n:
        n -= 1
    return n


INT32_MAX = 2**31 - 1


def check_int32(cfg: TrainConfig, n_agents: int, obs_dim: int) -> None:
    """ConfigError where an array of one chunk would have more than 2^31 - 1 elements: the
    seeds' transitions of one iteration (their local observations the largest), or one credit
    pass's hidden layer (states x coalitions per state x width)."""
    batch = cfg.num_seeds * cfg.steps_per_iteration
    if batch * max(1, n_agents * obs_dim) > INT32_MAX:
        raise ConfigError(
            "--num-envs" if cfg.num_envs >= cfg.rollout_length else "--rollout-length",
            f"seeds x num_envs x rollout_length = {batch:,} transitions of {n_agents} x "
            f"{obs_dim} observations exceed 2^31 - 1 elements per array (JAX's int32 "
            "indexing): use fewer envs, steps or seeds",
        )
    layer = cfg.num_seeds * cfg.credit_pass_states * cfg.coalition_values_per_state(n_agents)
    if layer * cfg.credit_width > INT32_MAX:
        raise ConfigError(
            "--credit-chunk",
            f"one credit pass values {layer:,} coalitions at once ({cfg.credit_width} units wide), "
            "more than 2^31 - 1 elements per hidden layer: give --credit-chunk a smaller "
            "divisor of num_envs x rollout_length (or fewer --num-samples)",
        )
