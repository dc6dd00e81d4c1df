"""Zero-padded MLPs for the paper's MARL baselines (section 4.2): MAPPO and MADDPG.

The paper's MAPPO uses "standard MLPs, where variable-sized observations are naively
handled via zero-padding to the maximum possible task limit observed during training";
MADDPG maps continuous outputs to discrete task indices. Both read fixed-width vectors:

Local input (one per agent; the same information as the STGGA actor reads):

==================  ======================  =============================================
part                width                   content
==================  ======================  =============================================
agent               6                       ``obs["agent"]`` (s_i^a)
slot j < K_pad      12 each                 ``tasks`` (5) || ``edges`` (3) || ``claims``
                                            (3) || present (1) [|| ``relayed`` (1), with
                                            ``MLPActorConfig.relay``] [|| finishes before
                                            the horizon (1), with ``MLPActorConfig.finish``];
                                            zeros when empty
==================  ======================  =============================================

Slots follow the env's order (nearest first), so when an agent observes more than K_pad
tasks the farthest are dropped (:func:`local_input` counts them). Actions: {0 = idle} U the
K_pad slots, masked by the legal-action mask; ``forward`` maps them back to the env's K
slots (slots past K_pad get ``MASKED_LOGIT``).

Global state (the centralised critics; one per env step):

==================  ======================  =============================================
part                width                   content
==================  ======================  =============================================
agent i < N         14 each                 s_i^a (6) || in_service || has_target ||
                                            the target task's global features (6)
task column < cap   7 each                  ``global_tasks`` (6) || present (1)
==================  ======================  =============================================

Open tasks past ``task_cap`` (the global list is in arrival order: the newest) are dropped
from the task part (an agent's target still shows in its own block).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stagrl.config import ScenarioConfig
from stagrl.env.observation import (
    AGENT_FEATURES,
    CLAIM_FEATURES,
    EDGE_FEATURES,
    GLOBAL_TASK_FEATURES,
    TASK_FEATURES,
)
from stagrl.env.rules import Kinematics, finishes_in_time
from stagrl.models.stgga import MASKED_LOGIT
from stagrl.utils import (
    ConfigBase,
    check_agent_obs,
    check_global_obs,
    check_shape,
    doc_field,
    is_int,
)

SLOT_FEATURES = TASK_FEATURES + EDGE_FEATURES + CLAIM_FEATURES + 1  # + present flag
AGENT_BLOCK = AGENT_FEATURES + 2 + GLOBAL_TASK_FEATURES  # + in_service, has_target, target
GLOBAL_SLOT = GLOBAL_TASK_FEATURES + 1  # + present flag
ACTION_EMBED = 2 + TASK_FEATURES  # MADDPG critic: [free, p_idle, sum_k p_k tasks_k]


def local_dim(k_pad: int, relay: bool = False, finish: bool = False) -> int:
    """Width of the padded local input for ``k_pad`` slots (``relay``: + the relayed flag;
    ``finish``: + the finishes-before-the-horizon flag)."""
    return AGENT_FEATURES + k_pad * (SLOT_FEATURES + int(relay) + int(finish))


def state_dim(num_agents: int, task_cap: int) -> int:
    """Width of the padded global state for ``num_agents`` agents and ``task_cap`` tasks."""
    return num_agents * AGENT_BLOCK + task_cap * GLOBAL_SLOT


def _fit(x: Tensor, width: int, dim: int, fill: float | bool) -> Tensor:
    """Truncate or pad ``x`` along ``dim`` to ``width`` with ``fill``."""
    size = x.shape[dim]
    if size >= width:
        return x.narrow(dim, 0, width)
    shape = list(x.shape)
    shape[dim] = width - size
    return torch.cat([x, x.new_full(shape, fill)], dim)


def local_input(
    obs: dict[str, Tensor],
    k_pad: int,
    relay: bool = False,
    yield_claimed: bool = False,
    finish: Kinematics | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Zero-padded local input ``[B, N, 6 + 12 K_pad]`` (``relay``: one more per slot, the
    relayed flag; ``finish``, the scenario's :class:`~stagrl.env.rules.Kinematics`: one
    more, whether the slot can be finished before the horizon, from ``obs["time_left"]``),
    the action mask over {idle} U the K_pad slots ``[B, N, K_pad+1]`` (``yield_claimed``:
    a slot a heard agent flies to is not an action, as ``ActorConfig.yield_claimed``) and
    the number of observed tasks dropped per agent (those past the first K_pad slots)
    ``[B, N]``."""
    b, n = check_agent_obs(obs, AGENT_FEATURES)
    mask = obs["task_mask"].bool()
    k = mask.shape[-1] if mask.dim() == 3 else -1
    check_shape("obs['task_mask']", mask, (b, n, k))
    check_shape("obs['tasks']", obs["tasks"], (b, n, k, TASK_FEATURES))
    check_shape("obs['edges']", obs["edges"], (b, n, k, EDGE_FEATURES))
    check_shape("obs['claims']", obs["claims"], (b, n, k, CLAIM_FEATURES))
    check_shape("obs['action_mask']", obs["action_mask"], (b, n, k + 1))
    dt = obs["tasks"].dtype
    parts = [obs["tasks"], obs["edges"], obs["claims"], mask.unsqueeze(-1).to(dt)]
    if relay:  # ours: relayed information (ScenarioConfig.relay_hops)
        check_shape("obs['relayed']", obs["relayed"], (b, n, k))
        parts.append(obs["relayed"].unsqueeze(-1).to(dt))
    if finish is not None:  # ours: the clock, as ActorConfig.finish
        check_shape("obs['time_left']", obs["time_left"], (b, n))
        fin = finishes_in_time(obs["tasks"], obs["edges"], obs["time_left"], finish)
        parts.append(fin.unsqueeze(-1).to(dt))
    slots = torch.cat(parts, -1).masked_fill(~mask.unsqueeze(-1), 0.0)  # [B, N, K, 12(+2)]
    slots = _fit(slots, k_pad, 2, 0.0)  # [B, N, K_pad, 12(+2)]
    x = torch.cat([obs["agent"], slots.reshape(b, n, -1)], -1)
    legal = obs["action_mask"][..., 1:].bool() & mask  # [B, N, K]
    if yield_claimed:  # ours: first come, first served
        legal &= ~(obs["claims"][..., 0] > 0)
    amask = torch.cat([obs["action_mask"][..., :1].bool(), _fit(legal, k_pad, 2, False)], -1)
    dropped = mask[..., k_pad:].sum(-1)  # [B, N]
    return x, amask, dropped


def slot_tasks(x: Tensor, k_pad: int) -> Tensor:
    """The task features of each padded slot, ``[..., K_pad, 5]``, from a local input (of
    slot width: 12, and one more for each of the relayed and the finish flags)."""
    width = (x.shape[-1] - AGENT_FEATURES) // k_pad
    slots = x[..., AGENT_FEATURES:].reshape(*x.shape[:-1], k_pad, width)
    return slots[..., :TASK_FEATURES]


def global_input(obs: dict[str, Tensor], task_cap: int) -> tuple[Tensor, Tensor]:
    """Zero-padded global state ``[B, N * 14 + task_cap * 7]`` and the number of open
    tasks dropped from its task part ``[B]``. The first ``N * 14`` entries are the agent
    blocks (see :func:`agent_blocks`)."""
    b, n, a = check_global_obs(obs, AGENT_FEATURES, GLOBAL_TASK_FEATURES)
    tasks = obs["global_tasks"]
    tmask = obs["global_task_mask"].bool()
    tasks = tasks.masked_fill(~tmask.unsqueeze(-1), 0.0)
    target = obs["global_target"]
    has = (target >= 0) & (target < a)  # [B, N]
    if a:
        col = target.clamp(0, a - 1).unsqueeze(-1).expand(b, n, GLOBAL_TASK_FEATURES)
        t_feat = tasks.gather(1, col) * has.unsqueeze(-1)  # [B, N, 6]
    else:
        t_feat = tasks.new_zeros(b, n, GLOBAL_TASK_FEATURES)
    dt = obs["agent"].dtype
    agents = torch.cat(
        [obs["agent"], obs["in_service"].to(dt).unsqueeze(-1), has.to(dt).unsqueeze(-1), t_feat],
        -1,
    )  # [B, N, 14]
    cols = torch.cat([tasks, tmask.unsqueeze(-1).to(dt)], -1)  # [B, A, 7]
    cols = _fit(cols, task_cap, 1, 0.0)  # [B, cap, 7]
    state = torch.cat([agents.reshape(b, n * AGENT_BLOCK), cols.reshape(b, -1)], -1)
    return state, tmask[:, task_cap:].sum(-1)


def agent_blocks(state: Tensor, num_agents: int) -> Tensor:
    """The per-agent blocks ``[B, N, 14]`` of a global state ``[B, D]``."""
    return state[:, : num_agents * AGENT_BLOCK].reshape(state.shape[0], num_agents, AGENT_BLOCK)


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    # MAPPO's orthogonal initialisation (gain sqrt 2 for ReLU layers, small for outputs)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def _trunk(width: int, layers: int) -> nn.Sequential:
    """``layers - 1`` more [Linear, ReLU] of ``width`` (the first layer is built apart)."""
    mods: list[nn.Module] = []
    for _ in range(layers - 1):
        mods += [_init(nn.Linear(width, width), math.sqrt(2)), nn.ReLU()]
    return nn.Sequential(*mods)


# ---------------------------------------------------------------------- configs
@dataclass(frozen=True)
class MLPActorConfig(ConfigBase):
    """Zero-padded MLP actor of the MAPPO and MADDPG baselines."""

    hidden: int = doc_field("hidden width (official MAPPO / MADDPG: 64)", default=64)
    layers: int = doc_field("hidden layers (official MAPPO / MADDPG: 2)", default=2)
    layer_norm: bool = doc_field(
        "LayerNorm on the input (MAPPO use_feature_normalization)", default=True
    )
    k_pad: int | None = doc_field(
        "padded task slots K_pad; None = calibrate: the largest number of observed tasks in "
        "a calibration rollout (recorded in the checkpoint)",
        default=None,
    )
    relay: bool = doc_field(
        "read the relayed flag of each slot (ours; with ScenarioConfig.relay_hops)",
        default=False,
    )
    yield_claimed: bool = doc_field(
        "no slot a heard agent is flying to can be chosen: first come, first served (ours; "
        "as ActorConfig.yield_claimed)",
        default=False,
    )
    finish: bool = doc_field(
        "read the clock (ours; as ActorConfig.finish): each slot also says whether its task "
        "can be finished before the horizon, from obs['time_left']",
        default=False,
    )

    def __post_init__(self) -> None:
        self.need_positive_ints("hidden", "layers")
        self.need_bools("layer_norm", "relay", "yield_claimed", "finish")
        self.need(
            self.k_pad is None or (is_int(self.k_pad) and self.k_pad > 0),
            f"k_pad must be None or a positive integer, got {self.k_pad!r}",
        )


@dataclass(frozen=True)
class MLPCriticConfig(ConfigBase):
    """Centralised MLP critic (MAPPO's V_i(s), MADDPG's Q_i(s, a_1..a_N))."""

    hidden: int = doc_field("hidden width (official MAPPO / MADDPG: 64)", default=64)
    layers: int = doc_field("hidden layers (official MAPPO / MADDPG: 2)", default=2)
    layer_norm: bool = doc_field(
        "LayerNorm on the global and the per-agent input (MAPPO feature normalisation)",
        default=True,
    )
    task_cap: int | None = doc_field(
        "task columns of the padded global state; None = calibrate: the largest number of "
        "open tasks in a calibration rollout (recorded in the checkpoint)",
        default=None,
    )

    def __post_init__(self) -> None:
        self.need_positive_ints("hidden", "layers")
        self.need_bools("layer_norm")
        self.need(
            self.task_cap is None or (is_int(self.task_cap) and self.task_cap > 0),
            f"task_cap must be None or a positive integer, got {self.task_cap!r}",
        )


# ---------------------------------------------------------------------- actor
class MLPActor(nn.Module):
    """Shared decentralised MLP actor over the zero-padded local input.

    Same interface as :class:`~stagrl.models.stgga.STGGAActor`: ``forward(obs, state,
    reset) -> (logits [B, N, K+1], state, extras)``; it is stateless, so the state (an
    empty dict) is returned unchanged. ``extras["dropped"]`` [B, N] counts the observed
    tasks past K_pad; ``dropped_tasks`` / ``observed_tasks`` add them up over every call
    (:meth:`pop_counters` reads and clears them). MAPPO samples from the logits; MADDPG
    reads them as its continuous output (Gumbel-softmax in training, argmax at evaluation).
    """

    def __init__(self, config: MLPActorConfig, kinematics: Kinematics | None = None) -> None:
        super().__init__()
        if not isinstance(config, MLPActorConfig):
            raise ValueError(f"config must be an MLPActorConfig, got {type(config).__name__}")
        if config.k_pad is None:
            raise ValueError("MLPActorConfig.k_pad is not set (calibrate it before training)")
        self.cfg = config
        self.k_pad = config.k_pad
        # the flight constants of the finish flag (ActorConfig.finish); None = the default's
        self.kinematics = kinematics if kinematics is not None else Kinematics.of(ScenarioConfig())
        d_in, h = local_dim(config.k_pad, config.relay, config.finish), config.hidden
        self.norm = nn.LayerNorm(d_in) if config.layer_norm else nn.Identity()
        self.body = nn.Sequential(
            _init(nn.Linear(d_in, h), math.sqrt(2)), nn.ReLU(), *_trunk(h, config.layers)
        )
        self.out = _init(nn.Linear(h, config.k_pad + 1), 0.01)  # near-uniform first policy
        self.dropped_tasks = 0
        self.observed_tasks = 0

    def initial_state(self, batch: int, num_agents: int) -> dict[str, Tensor]:
        """No recurrent state (MAPPO's MLP variant)."""
        return {}

    def encode(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """:func:`local_input` with this actor's ``k_pad``, ``relay``, ``yield_claimed`` and
        ``finish``."""
        finish = self.kinematics if self.cfg.finish else None
        return local_input(obs, self.k_pad, self.cfg.relay, self.cfg.yield_claimed, finish)

    def padded_logits(self, x: Tensor, amask: Tensor) -> Tensor:
        """Logits over {idle} U the K_pad slots ``[..., K_pad+1]`` of a local input
        ``[..., D]``; illegal actions get ``MASKED_LOGIT``."""
        logits = self.out(self.body(self.norm(x)))
        return logits.masked_fill(~amask, MASKED_LOGIT)

    def forward(
        self, obs: dict[str, Tensor], state: dict[str, Tensor], reset: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        x, amask, dropped = self.encode(obs)
        logits = self.padded_logits(x, amask)  # [B, N, K_pad+1]
        k = obs["task_mask"].shape[-1]
        # back to the env's K slots: slot j is the same task in both (nearest first)
        logits = _fit(logits, k + 1, 2, MASKED_LOGIT)  # [B, N, K+1]
        self.dropped_tasks += int(dropped.sum())
        self.observed_tasks += int(obs["task_mask"].sum())
        return logits, state, {"dropped": dropped}

    def pop_counters(self) -> dict[str, float]:
        """Dropped and observed task-slot counts since the last call (then cleared)."""
        out = {"pad/dropped_tasks": self.dropped_tasks, "pad/observed_tasks": self.observed_tasks}
        self.dropped_tasks = self.observed_tasks = 0
        return out


# ---------------------------------------------------------------------- critics
class _CentralMLP(nn.Module):
    """``out_i = MLP([g || p_i])`` for a global input g ``[B, G]`` shared by the agents and
    per-agent parts p_i ``[B, N, P]``. The first layer is split, ``W [g || p_i] = W_g g +
    W_p p_i``, so g is projected once per env step, not once per agent."""

    def __init__(self, g_dim: int, p_dim: int, hidden: int, layers: int, layer_norm: bool):
        super().__init__()
        self.g_norm = nn.LayerNorm(g_dim) if layer_norm else nn.Identity()
        self.p_norm = nn.LayerNorm(p_dim) if layer_norm else nn.Identity()
        self.g_in = _init(nn.Linear(g_dim, hidden), math.sqrt(2))
        self.p_in = nn.Linear(p_dim, hidden, bias=False)
        nn.init.orthogonal_(self.p_in.weight, math.sqrt(2))
        self.body = _trunk(hidden, layers)
        self.head = _init(nn.Linear(hidden, 1), 1.0)

    def forward(self, g: Tensor, p: Tensor) -> Tensor:
        """``g`` [B, G], ``p`` [B, N, P] -> [B, N]; or ``p`` [B, P] (one agent a row) -> [B]."""
        gh = self.g_in(self.g_norm(g))  # [B, H]
        h = (gh.unsqueeze(1) if p.dim() == 3 else gh) + self.p_in(self.p_norm(p))
        return self.head(self.body(torch.relu(h))).squeeze(-1)


class MLPCritic(nn.Module):
    """MAPPO's centralised critic: V_i = MLP([s || one-hot(i) || agent block i]) with the
    zero-padded global state s (see the module docstring). Per-agent values ``[B, N]``
    (the rewards are per agent, eq. 7)."""

    def __init__(self, config: MLPCriticConfig, scenario: ScenarioConfig) -> None:
        super().__init__()
        if not isinstance(config, MLPCriticConfig):
            raise ValueError(f"config must be an MLPCriticConfig, got {type(config).__name__}")
        if config.task_cap is None:
            raise ValueError("MLPCriticConfig.task_cap is not set (calibrate it before training)")
        self.cfg = config
        self.num_agents = scenario.num_agents
        n = self.num_agents
        self.net = _CentralMLP(
            state_dim(n, config.task_cap), n + AGENT_BLOCK, config.hidden, config.layers,
            config.layer_norm,
        )  # fmt: skip
        self.register_buffer("eye", torch.eye(n), persistent=False)

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        b, n = check_agent_obs(obs, AGENT_FEATURES)
        if n != self.num_agents:
            raise ValueError(f"critic built for {self.num_agents} agents, got {n}")
        state, _ = global_input(obs, self.cfg.task_cap)
        per_agent = torch.cat([self.eye.expand(b, n, n), agent_blocks(state, n)], -1)
        return self.net(state, per_agent)  # [B, N]


class QCritic(nn.Module):
    """MADDPG's centralised critic Q_i(s, a_1..a_N) with shared parameters: Q_i =
    MLP([s || e_1..e_N || one-hot(i) || agent block i || e_i]), where e_j ``[7]`` embeds
    agent j's action (``stagrl.algorithms.maddpg.action_embedding``). ``[B, N]``."""

    def __init__(self, config: MLPCriticConfig, scenario: ScenarioConfig) -> None:
        super().__init__()
        if not isinstance(config, MLPCriticConfig):
            raise ValueError(f"config must be an MLPCriticConfig, got {type(config).__name__}")
        if config.task_cap is None:
            raise ValueError("MLPCriticConfig.task_cap is not set (calibrate it before training)")
        self.cfg = config
        self.num_agents = n = scenario.num_agents
        self.net = _CentralMLP(
            state_dim(n, config.task_cap) + n * ACTION_EMBED, n + AGENT_BLOCK + ACTION_EMBED,
            config.hidden, config.layers, config.layer_norm,
        )  # fmt: skip
        self.register_buffer("eye", torch.eye(n), persistent=False)

    def forward(self, state: Tensor, action_emb: Tensor, agent: Tensor | None = None) -> Tensor:
        """``state`` [B, D] (:func:`global_input`), ``action_emb`` [B, N, 7] -> Q [B, N];
        with ``agent`` [B] (long) only Q of that agent in each row, [B]."""
        b, n = state.shape[0], self.num_agents
        check_shape("action_emb", action_emb, (b, n, ACTION_EMBED))
        g = torch.cat([state, action_emb.reshape(b, n * ACTION_EMBED)], -1)
        p = torch.cat([self.eye.expand(b, n, n), agent_blocks(state, n), action_emb], -1)
        if agent is not None:
            p = p[torch.arange(b, device=p.device), agent]  # [B, P]
        return self.net(g, p)


# ---------------------------------------------------------------------- factories
def _check_scenario(scenario: ScenarioConfig | None) -> ScenarioConfig:
    scenario = scenario if scenario is not None else ScenarioConfig()
    if not isinstance(scenario, ScenarioConfig):
        raise ValueError(f"scenario must be a ScenarioConfig, got {type(scenario).__name__}")
    return scenario


def make_mlp_actor(
    config: MLPActorConfig | None = None, scenario: ScenarioConfig | None = None
) -> MLPActor:
    """Factory for trainers. The actor is independent of N; it reads from ``scenario`` only
    the flight constants of the finish flag (``MLPActorConfig.finish``)."""
    scenario = _check_scenario(scenario)
    return MLPActor(config if config is not None else MLPActorConfig(), Kinematics.of(scenario))


def make_mlp_critic(
    config: MLPCriticConfig | None = None, scenario: ScenarioConfig | None = None
) -> MLPCritic:
    """Factory for trainers; ``scenario.num_agents`` fixes the state width."""
    return MLPCritic(config if config is not None else MLPCriticConfig(), _check_scenario(scenario))


def make_q_critic(
    config: MLPCriticConfig | None = None, scenario: ScenarioConfig | None = None
) -> QCritic:
    """Factory for the MADDPG trainer; ``scenario.num_agents`` fixes the input width."""
    return QCritic(config if config is not None else MLPCriticConfig(), _check_scenario(scenario))
