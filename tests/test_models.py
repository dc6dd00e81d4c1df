"""Model invariances: slot permutation, padding, gate memory, K = 0, reset, critic topology.

``python tests/test_models.py`` runs the actor latency micro-benchmark (not a test).
"""

import itertools

import pytest
import torch
from conftest import SMALL, chosen_slot, random_actions, roll_actor
from torch.distributions import Categorical
from torch.testing import assert_close

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.models import (
    MASKED_LOGIT,
    ActorConfig,
    CriticConfig,
    STGGAActor,
    TopologyAwareCritic,
    make_actor,
    make_critic,
)
from stagrl.models.tac_critic import propagation_entries

SMALL_ACTOR = ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16)


# ----------------------------------------------------------------------------- helpers
def local_obs(
    b: int, n: int, k: int, counts: torch.Tensor, seed: int = 0, first_id: int = 0
) -> dict[str, torch.Tensor]:
    """Random local observations; row (e, i) has ``counts[e, i]`` observed slots first."""
    gen = torch.Generator().manual_seed(seed)
    mask = torch.arange(k) < counts.unsqueeze(-1)  # [B, N, K]
    delta = torch.randn(b, n, k, 2, generator=gen)
    dist = delta.norm(dim=-1, keepdim=True)
    edges = torch.cat([delta / (dist + 1e-6), dist / 3], -1) * mask.unsqueeze(-1)
    tasks = torch.rand(b, n, k, 5, generator=gen) * mask.unsqueeze(-1)
    claimed = (torch.rand(b, n, k, 1, generator=gen) < 0.5).float()
    lead = torch.rand(b, n, k, 1, generator=gen) * 2 - 1
    nearer = (torch.rand(b, n, k, 1, generator=gen) < 0.3).float()
    claims = torch.cat([claimed, lead * claimed, nearer], -1) * mask.unsqueeze(-1)
    ids = first_id + torch.randperm(1000, generator=gen)[: b * n * k].view(b, n, k)
    return {
        "agent": torch.rand(b, n, 6, generator=gen),
        "tasks": tasks,
        "edges": edges,
        "claims": claims,
        "task_mask": mask,
        "task_id": torch.where(mask, ids, -1),
        "action_mask": torch.cat([torch.ones(b, n, 1, dtype=torch.bool), mask], -1),
    }


def permute_slots(obs: dict, perm: torch.Tensor) -> dict:
    """Apply ``perm [B, N, K]`` (new slot j holds old slot perm[j]) to every slot tensor."""
    out = dict(obs)
    for key in ("tasks", "edges", "claims"):
        out[key] = obs[key].gather(2, perm.unsqueeze(-1).expand_as(obs[key]))
    for key in ("task_mask", "task_id"):
        out[key] = obs[key].gather(2, perm)
    out["action_mask"] = torch.cat(
        [obs["action_mask"][..., :1], obs["action_mask"][..., 1:].gather(2, perm)], -1
    )
    return out


def pad_slots(obs: dict, extra: int, seed: int = 1) -> dict:
    """Append ``extra`` masked slots holding garbage features."""
    gen = torch.Generator().manual_seed(seed)
    b, n, _ = obs["task_mask"].shape
    out = dict(obs)
    out["tasks"] = torch.cat([obs["tasks"], 5 * torch.randn(b, n, extra, 5, generator=gen)], 2)
    out["edges"] = torch.cat([obs["edges"], 5 * torch.randn(b, n, extra, 3, generator=gen)], 2)
    out["claims"] = torch.cat([obs["claims"], 5 * torch.randn(b, n, extra, 3, generator=gen)], 2)
    no = torch.zeros(b, n, extra, dtype=torch.bool)
    out["task_mask"] = torch.cat([obs["task_mask"], no], 2)
    out["task_id"] = torch.cat([obs["task_id"], torch.full((b, n, extra), -1)], 2)
    out["action_mask"] = torch.cat([obs["action_mask"], no], 2)
    return out


def gate_by_id(state: dict, task_id: int) -> torch.Tensor:
    """The remembered gate of ``task_id`` in row (0, 0) of a state."""
    slot = (state["gate_ids"][0, 0] == task_id).nonzero()
    assert slot.numel() == 1, f"task {task_id} should be remembered exactly once"
    return state["gate"][0, 0, int(slot)]


def actor(config: ActorConfig = SMALL_ACTOR, seed: int = 0) -> STGGAActor:
    torch.manual_seed(seed)
    return make_actor(config, SMALL)


def global_obs(b: int, n: int, a: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random global observation with tasks spread near the agents (normalised positions)."""
    gen = torch.Generator().manual_seed(seed)
    agent = torch.rand(b, n, 6, generator=gen)
    tasks = torch.rand(b, a, 6, generator=gen)
    tasks[..., 5] = 0.0
    return {
        "agent": agent,
        "in_service": torch.zeros(b, n, dtype=torch.bool),
        "global_tasks": tasks,
        "global_task_mask": torch.ones(b, a, dtype=torch.bool),
        "global_target": torch.full((b, n), -1),
    }


def critic(config: CriticConfig | None = None, seed: int = 0) -> TopologyAwareCritic:
    torch.manual_seed(seed)
    return make_critic(config if config is not None else CriticConfig(hidden=16), SMALL)


# ----------------------------------------------------------------------------- configs
def test_configs_defaults_and_roundtrip():
    assert ActorConfig().hidden == 64 and ActorConfig().heads == 4
    assert ActorConfig().head_dim == 16 and ActorConfig().gru_hidden == 64
    assert ActorConfig.from_dict(ActorConfig().to_dict()) == ActorConfig()
    assert CriticConfig.from_dict(CriticConfig().to_dict()) == CriticConfig()


@pytest.mark.parametrize(
    "changes",
    [
        {"hidden": 0},
        {"heads": -1},
        {"head_dim": 2.0},
        {"gru_hidden": True},
        {"pad_width": 0},
        {"gate": 1},
        {"edge_features": "yes"},
        {"masking": None},
        {"negative_slope": 1.0},
        {"negative_slope": -0.1},
        {"slack": 1},
        {"prior": -1.0},
        {"prior": True},
        {"prior": 1.0, "intent": False},
        {"prior_yield": True},
        {"prior": 1.0, "prior_yield": 1},
        {"yield_claimed": True, "intent": False},
        {"unknown": 3},
    ],
)
def test_invalid_actor_config_raises(changes):
    with pytest.raises(ValueError, match="invalid ActorConfig"):
        ActorConfig.from_dict({**ActorConfig().to_dict(), **changes})


@pytest.mark.parametrize(
    "changes",
    [
        {"hidden": 0},
        {"layers": 0},
        {"beta": -1.0},
        {"beta": float("nan")},
        {"sigma_c": 0.0},
        {"sigma_c": float("inf")},
        {"global_pool": 0},
        {"gamma": 1},
    ],
)
def test_invalid_critic_config_raises(changes):
    with pytest.raises(ValueError, match="invalid CriticConfig"):
        CriticConfig.from_dict({**CriticConfig().to_dict(), **changes})


def test_default_parameter_counts_are_small():
    n_actor = sum(p.numel() for p in make_actor(ActorConfig(), ScenarioConfig()).parameters())
    n_critic = sum(p.numel() for p in make_critic(CriticConfig(), ScenarioConfig()).parameters())
    assert 0 < n_actor < 200_000 and 0 < n_critic < 200_000


def test_bad_shapes_raise():
    net = actor()
    obs = local_obs(2, 3, 4, torch.full((2, 3), 2))
    with pytest.raises(ValueError, match="state\\['gru'\\]"):
        net(obs, net.initial_state(2, 4))
    bad = {**obs, "action_mask": obs["action_mask"][..., :-1]}
    with pytest.raises(ValueError, match="action_mask"):
        net(bad, net.initial_state(2, 3))


# ----------------------------------------------------------------------------- actor
def test_slot_permutation_permutes_logits():
    net = actor()
    b, n, k = 2, 3, 5
    counts = torch.tensor([[5, 3, 0], [1, 4, 2]])
    prev = local_obs(b, n, k, counts, seed=0)
    _, state, _ = net(prev, net.initial_state(b, n))
    obs = local_obs(b, n, k, counts, seed=1)
    obs["task_id"] = torch.where(obs["task_mask"], prev["task_id"].roll(1, dims=2), -1)
    perm = torch.stack(
        [torch.randperm(k, generator=torch.Generator().manual_seed(i)) for i in range(b * n)]
    ).view(b, n, k)
    logits, new_state, extras = net(obs, state)
    p_logits, p_state, p_extras = net(permute_slots(obs, perm), state)
    assert state["gate_ids"].ge(0).any(), "the previous step must leave gates to carry"
    assert_close(p_logits[..., 0], logits[..., 0])
    assert_close(p_logits[..., 1:], logits[..., 1:].gather(2, perm))
    assert_close(p_state["gru"], new_state["gru"])
    assert_close(
        p_extras["attention"],
        extras["attention"].gather(3, perm.unsqueeze(2).expand_as(extras["attention"])),
    )
    assert_close(
        p_extras["gate"], extras["gate"].gather(2, perm.unsqueeze(-1).expand_as(extras["gate"]))
    )


def test_slot_permutation_is_not_trivially_invariant():
    """Guard for the test above: slots do matter, so identical logits would be a bug."""
    net = actor()
    obs = local_obs(1, 1, 4, torch.tensor([[4]]))
    logits, _, _ = net(obs, net.initial_state(1, 1))
    assert (logits[0, 0, 1:].diff().abs() > 0).all()


@pytest.mark.parametrize(
    "config",
    [SMALL_ACTOR, ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16, masking=False)],
)
def test_extra_masked_padding_changes_nothing(config):
    net = actor(config)
    b, n, k = 2, 3, 4
    counts = torch.tensor([[4, 2, 0], [1, 3, 4]])
    obs0 = local_obs(b, n, k, counts, seed=0)
    _, state, _ = net(obs0, net.initial_state(b, n))
    obs = local_obs(b, n, k, counts, seed=1)
    obs["task_id"] = obs0["task_id"]
    logits, new_state, extras = net(obs, state)
    p_logits, p_state, p_extras = net(pad_slots(obs, 3), state)
    assert p_logits.shape == (b, n, k + 4)
    assert_close(p_logits[..., : k + 1], logits)
    assert (p_logits[..., k + 1 :] == MASKED_LOGIT).all()
    assert_close(p_state["gru"], new_state["gru"])
    assert_close(p_extras["attention"][..., :k], extras["attention"])
    assert (p_extras["attention"][..., k:] == 0).all()
    # and one more step from either state gives the same result
    nxt = local_obs(b, n, k, counts, seed=2)
    nxt["task_id"] = obs["task_id"]
    assert_close(net(nxt, p_state)[0], net(nxt, new_state)[0])


def test_gate_follows_task_id_across_slots():
    net = actor()
    k = 3
    step1 = local_obs(1, 1, k, torch.tensor([[2]]), seed=0)
    step1["task_id"][0, 0, :2] = torch.tensor([10, 11])
    _, state, _ = net(step1, net.initial_state(1, 1))

    # next step: task 11 stayed in slot 1, task 12 is new in slot 0 ...
    stayed = local_obs(1, 1, k, torch.tensor([[2]]), seed=1)
    stayed["task_id"][0, 0, :2] = torch.tensor([12, 11])
    # ... or the same tasks with 11 moved to slot 0
    moved = permute_slots(stayed, torch.tensor([[[1, 0, 2]]]))
    _, s_stayed, _ = net(stayed, state)
    _, s_moved, _ = net(moved, state)
    _, s_fresh, _ = net(stayed, net.initial_state(1, 1))
    assert_close(gate_by_id(s_moved, 11), gate_by_id(s_stayed, 11))
    # the memory matters: a task seen before differs from a fresh one
    assert (gate_by_id(s_stayed, 11) - gate_by_id(s_fresh, 11)).abs().max() > 1e-4
    # a new id starts from zero memory, in any slot
    assert_close(gate_by_id(s_stayed, 12), gate_by_id(s_fresh, 12))
    assert_close(gate_by_id(s_moved, 12), gate_by_id(s_fresh, 12))


def test_slot_with_new_task_id_starts_from_zero():
    net = actor()
    step1 = local_obs(1, 1, 2, torch.tensor([[2]]), seed=0)
    step1["task_id"][0, 0] = torch.tensor([10, 11])
    _, state, _ = net(step1, net.initial_state(1, 1))
    step2 = dict(step1)
    step2["task_id"] = torch.tensor([[[20, 11]]])  # slot 0 now holds another task
    _, s2, _ = net(step2, state)
    _, s_fresh, _ = net(step2, net.initial_state(1, 1))
    _, s_same, _ = net(step1, state)
    assert_close(gate_by_id(s2, 20), gate_by_id(s_fresh, 20))
    assert (gate_by_id(s_same, 10) - gate_by_id(s_fresh, 20)).abs().max() > 1e-4


def test_k_zero_gives_finite_idle_only_logits():
    net = actor()
    b, n = 2, 3
    empty = local_obs(b, n, 0, torch.zeros(b, n, dtype=torch.long))
    logits, state, extras = net(empty, net.initial_state(b, n))
    assert logits.shape == (b, n, 1) and torch.isfinite(logits).all()
    assert extras["attention"].shape == (b, n, SMALL_ACTOR.heads, 0)
    assert (Categorical(logits=logits).sample() == 0).all()
    # K > 0 -> K = 0 -> K > 0 works and stays finite
    obs = local_obs(b, n, 3, torch.tensor([[3, 0, 1], [2, 2, 0]]))
    _, state, _ = net(obs, state)
    logits, state, _ = net(empty, state)
    assert torch.isfinite(logits).all() and state["gate"].shape == (b, n, 0, SMALL_ACTOR.hidden)
    logits, _, _ = net(obs, state)
    assert torch.isfinite(logits).all()


def test_agent_seeing_nothing_has_zero_attention_and_only_idle():
    net = actor()
    obs = local_obs(1, 2, 3, torch.tensor([[0, 3]]))
    logits, _, extras = net(obs, net.initial_state(1, 2))
    assert torch.isfinite(logits).all()
    assert (extras["attention"][0, 0] == 0).all()
    assert_close(extras["attention"][0, 1].sum(-1), torch.ones(SMALL_ACTOR.heads))
    probs = Categorical(logits=logits).probs
    assert probs[0, 0, 0] == 1 and (probs[0, 0, 1:] == 0).all()


def test_reset_zeroes_state():
    net = actor()
    b, n, k = 2, 3, 3
    counts = torch.tensor([[3, 1, 0], [2, 3, 1]])
    obs = local_obs(b, n, k, counts, seed=0)
    _, state, _ = net(obs, net.initial_state(b, n))
    _, state, _ = net(obs, state)
    fresh = net(obs, net.initial_state(b, n))
    carried = net(obs, state)
    assert (carried[0] - fresh[0]).abs().max() > 1e-6, "state must matter for this test"
    reset_all = net(obs, state, reset=torch.ones(b, dtype=torch.bool))
    assert_close(reset_all[0], fresh[0])
    assert_close(reset_all[1]["gru"], fresh[1]["gru"])
    assert_close(reset_all[1]["gate"], fresh[1]["gate"])
    rows = torch.tensor([[True, False, False], [False, False, True]])
    partial = net(obs, state, reset=rows)
    assert_close(partial[0][rows], fresh[0][rows])
    assert_close(partial[0][~rows], carried[0][~rows])


def test_gradients_reach_every_parameter():
    net = actor()
    obs = local_obs(2, 3, 4, torch.tensor([[4, 2, 0], [1, 3, 4]]))
    _, state, _ = net(obs, net.initial_state(2, 3))
    logits, _, _ = net(obs, state)
    dist = Categorical(logits=logits)
    (dist.log_prob(dist.sample()).sum() + dist.entropy().sum()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_edge_ablation_ignores_edges():
    net = actor(ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16, edge_features=False))
    obs = local_obs(1, 2, 3, torch.tensor([[3, 2]]))
    other = {**obs, "edges": torch.randn_like(obs["edges"])}
    assert_close(net(other, net.initial_state(1, 2))[0], net(obs, net.initial_state(1, 2))[0])


def test_intent_switch():
    """intent=False never reads obs['claims'] (it may be absent); intent=True reacts to it."""
    obs = local_obs(1, 2, 3, torch.tensor([[3, 2]]))
    off = actor(ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16, intent=False))
    bare = {key: v for key, v in obs.items() if key != "claims"}
    assert_close(off(bare, off.initial_state(1, 2))[0], off(obs, off.initial_state(1, 2))[0])
    on = actor()
    flipped = {**obs, "claims": obs["claims"].flip(-1) * obs["task_mask"].unsqueeze(-1)}
    a = on(obs, on.initial_state(1, 2))[0]
    b = on(flipped, on.initial_state(1, 2))[0]
    assert not torch.allclose(a, b)


def test_zero_padding_ablation_attends_to_padding_and_drops_far_slots():
    cfg = ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16, masking=False, pad_width=3)
    net = actor(cfg)
    obs = local_obs(1, 2, 5, torch.tensor([[5, 1]]))
    logits, state, extras = net(obs, net.initial_state(1, 2))
    assert state["gate"].shape == (1, 2, 3, cfg.hidden)
    assert (logits[0, 0, 4:] == MASKED_LOGIT).all()  # slots 3, 4 dropped (farthest)
    assert (logits[0, 0, :4] > MASKED_LOGIT).all()
    mass = extras["attention"].sum(-1)  # [1, 2, heads]
    assert (mass[0, 1] < 1 - 1e-3).all(), "one real task among 3 slots: padding gets mass"
    assert (Categorical(logits=logits).sample() <= obs["task_mask"].sum(-1)).all()


ABLATIONS = [
    ActorConfig(
        hidden=16,
        heads=2,
        head_dim=8,
        gru_hidden=16,
        gate=g,
        edge_features=e,
        masking=m,
        pad_width=2,
    )
    for g, e, m in itertools.product([True, False], repeat=3)
]


@pytest.mark.parametrize(
    "config", ABLATIONS, ids=lambda c: f"g{c.gate:d}e{c.edge_features:d}m{c.masking:d}"
)
def test_ablations_run_in_env_and_sample_legal_actions(config):
    env = SwarmEnv(SMALL, num_envs=2, seed=3)
    obs = env.reset()
    net = actor(config)
    value = critic(CriticConfig(hidden=16, beta=0.0 if config.gate else 1.0))
    state = net.initial_state(2, SMALL.num_agents)
    gen = torch.Generator().manual_seed(0)
    for _ in range(25):
        with torch.no_grad():
            logits, state, extras = net(obs, state)
            values = value(obs)
        assert torch.isfinite(logits).all() and torch.isfinite(values).all()
        actions = Categorical(logits=logits).sample()
        legal = obs["action_mask"].gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        assert legal.all()
        assert torch.isfinite(extras["attention"]).all()
        actions = torch.where(obs["free"], actions, random_actions(obs, gen))
        obs, _, _, _ = env.step(actions)


# ----------------------------------------------------------------------------- critic
def test_critic_padding_task_nodes_change_nothing():
    net = critic()
    obs = global_obs(2, 4, 3)
    obs["global_target"] = torch.tensor([[0, 2, -1, 0], [1, -1, -1, 1]])
    values = net(obs)
    padded = dict(obs)
    garbage = 9 * torch.randn(2, 4, 6)
    garbage[..., :2] = obs["agent"][..., :2]  # on top of the agents: would be in range
    padded["global_tasks"] = torch.cat([obs["global_tasks"], garbage], 1)
    padded["global_task_mask"] = torch.cat(
        [obs["global_task_mask"], torch.zeros(2, 4, dtype=torch.bool)], 1
    )
    assert_close(net(padded), values)


def test_critic_propagation_is_the_normalised_adjacency_at_any_padding():
    # eq. 24 written block by block equals D^-1/2 (A_hat + I) D^-1/2 of adjacency(); its
    # entries do not depend on padded task columns, and passing it precomputed changes nothing
    net = critic()
    obs = global_obs(3, 5, 4)
    obs["global_target"] = torch.tensor([[0, 0, 2, -1, 0], [1, -1, -1, 1, 3], [-1] * 5])
    adj = net.adjacency(obs) + torch.eye(9)
    dinv = adj.sum(-1).rsqrt()
    prop = net.propagation(obs)
    assert_close(prop, dinv.unsqueeze(-1) * adj * dinv.unsqueeze(-2))
    padded = dict(obs)
    padded["global_tasks"] = torch.cat([obs["global_tasks"], torch.randn(3, 3, 6)], 1)
    padded["global_task_mask"] = torch.cat(
        [obs["global_task_mask"], torch.zeros(3, 3, dtype=torch.bool)], 1
    )
    wide = net.propagation(padded)
    assert torch.equal(wide[:, :9, :9], prop)
    assert torch.equal(wide[:, 9:, 9:], torch.eye(3).expand(3, 3, 3))
    assert not wide[:, 9:, :9].any() and not wide[:, :9, 9:].any()
    assert torch.equal(net({**obs, "propagation": prop}), net(obs))
    with pytest.raises(ValueError, match="propagation"):
        net({**obs, "propagation": wide})


def test_critic_permuting_agents_permutes_values():
    net = critic()
    obs = global_obs(2, 5, 4)
    obs["global_target"] = torch.tensor([[0, 0, 3, -1, 1], [2, -1, 2, 2, 0]])
    obs["in_service"] = torch.tensor([[False, False, True, False, False]] * 2)
    perm = torch.tensor([3, 0, 4, 1, 2])
    permuted = {
        **obs,
        "agent": obs["agent"][:, perm],
        "in_service": obs["in_service"][:, perm],
        "global_target": obs["global_target"][:, perm],
    }
    assert_close(net(permuted), net(obs)[:, perm])


def test_critic_permuting_tasks_changes_nothing():
    net = critic()
    obs = global_obs(1, 4, 4)
    obs["global_target"] = torch.tensor([[0, 0, 3, -1]])
    perm = torch.tensor([2, 0, 3, 1])  # new column j holds old column perm[j]
    inverse = torch.argsort(perm)
    target = obs["global_target"]
    permuted = {
        **obs,
        "global_tasks": obs["global_tasks"][:, perm],
        "global_target": torch.where(target >= 0, inverse[target.clamp_min(0)], -1),
    }
    assert_close(net(permuted), net(obs))


def conflict_pair(obs: dict) -> dict:
    """Agents 0 and 1 both target column 0, close together."""
    obs = dict(obs)
    agent = obs["agent"].clone()
    agent[:, 1, :2] = agent[:, 0, :2] + 0.01
    obs["agent"] = agent
    obs["global_target"] = torch.tensor([[0, 0, 1, -1]])
    return obs


def test_critic_conflict_changes_values_only_when_there_is_one():
    obs = global_obs(1, 4, 3)
    with_beta = critic(CriticConfig(hidden=16, beta=2.0))
    no_beta = critic(CriticConfig(hidden=16, beta=0.0))
    no_beta.load_state_dict(with_beta.state_dict())
    clash = conflict_pair(obs)
    assert (with_beta(clash) - no_beta(clash)).abs().max() > 1e-5
    calm = {**clash, "global_target": torch.tensor([[0, 2, 1, -1]])}
    assert_close(with_beta(calm), no_beta(calm), rtol=0, atol=0)


def test_critic_conflict_tensor_decays_with_agent_distance():
    net = critic(CriticConfig(hidden=16, beta=1.0, sigma_c=100.0))
    obs = conflict_pair(global_obs(1, 4, 3))
    near = net.adjacency(obs)[0]
    assert_close(near, near.T)
    d = float((obs["agent"][0, 0, :2] - obs["agent"][0, 1, :2]).norm()) * SMALL.world_size
    expected = torch.exp(torch.tensor(-(d**2) / (2 * 100.0**2)))
    assert_close(near[0, 1], expected)
    assert near[0, 2] == 0 and near[0, 0] == 0
    far = dict(obs)
    far["agent"] = obs["agent"].clone()
    far["agent"][0, 1, :2] = obs["agent"][0, 0, :2] + 0.2
    assert net.adjacency(far)[0, 0, 1] < near[0, 1]


def test_critic_base_adjacency_uses_radius_and_target():
    net = critic()
    obs = global_obs(1, 2, 2)
    radius = SMALL.obs_radius / SMALL.world_size
    obs["agent"][0, :, :2] = torch.tensor([[0.1, 0.1], [0.9, 0.9]])
    obs["global_tasks"][0, :, :2] = torch.tensor([[0.1 + 0.9 * radius, 0.1], [0.5, 0.5]])
    obs["global_target"] = torch.tensor([[-1, 1]])
    adj = net.adjacency(obs)[0]  # nodes: agent 0, agent 1, task 0, task 1
    assert adj[0, 2] == 1 and adj[2, 0] == 1  # within R_obs
    assert adj[0, 3] == 0 and adj[1, 2] == 0  # out of range, not targeted
    assert adj[1, 3] == 1 and adj[3, 1] == 1  # the target edge (0.57 normalised away)


@pytest.mark.parametrize(
    "config",
    [
        CriticConfig(hidden=16),
        CriticConfig(hidden=16, beta=2.5, layers=3, choice=True, time_to_go=True),
        CriticConfig(hidden=8, beta=0.0, global_pool=False, layers=1),
    ],
)
def test_sparse_critic_equals_dense_on_random_graphs(config):
    # message passing over the nonzeros of eq. 24 (folded input projections, the head's
    # pool half once per graph) against the dense product: values, and gradients of a loss
    # with the gradient penalty's double backward, at any padding, with shared targets
    net = critic(config)
    gen = torch.Generator().manual_seed(3)
    obs = global_obs(5, 7, 6, seed=3)
    obs["agent"][..., :2] = 0.5 + 0.1 * torch.randn(5, 7, 2, generator=gen)  # some in range
    obs["global_tasks"][..., :2] = 0.5 + 0.1 * torch.randn(5, 6, 2, generator=gen)
    obs["global_target"] = torch.randint(-1, 4, (5, 7), generator=gen)  # conflicts
    obs["global_task_mask"][0, 4:] = False  # padded columns inside the width
    obs["global_task_mask"][1] = False  # a graph without tasks
    obs["in_service"] = torch.rand(5, 7, generator=gen) < 0.3
    obs["service_left"] = torch.rand(5, 7, generator=gen)
    obs["time"] = torch.rand(5, generator=gen) * 50
    conflicts = net.adjacency(net._clean(obs)[0])[:, :7, :7]
    assert bool(conflicts.any()) == (config.beta > 0)  # the conflict block is used

    def run(sparse: bool, given: dict) -> tuple[torch.Tensor, list[torch.Tensor]]:
        net.sparse = sparse
        net.zero_grad(set_to_none=True)
        values = net(given)
        grads = torch.autograd.grad(values.mean(), list(net.parameters()), create_graph=True)
        penalty = sum(g.pow(2).sum() for g in grads)
        (values.pow(2).mean() + penalty).backward()
        return values.detach(), [p.grad.clone() for p in net.parameters()]

    dense_values, dense_grads = run(False, obs)
    entries = propagation_entries(net.propagation(obs))
    given = {**obs, "propagation_index": entries[0], "propagation_values": entries[1]}
    for sparse, inputs in ((True, obs), (True, given), (False, given)):
        values, grads = run(sparse, inputs)
        assert_close(values, dense_values, atol=1e-5, rtol=0)
        for a, b in zip(grads, dense_grads, strict=True):
            assert_close(a, b, atol=1e-4, rtol=1e-4)
    rows = torch.rand(5, 7, generator=gen) < 0.4  # values_at: the head on some agents only
    for sparse in (True, False):
        net.sparse = sparse
        with torch.no_grad():
            assert_close(net.values_at(given, rows), dense_values[rows], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="rows"):
        net.values_at(obs, rows[:, :3])
    net.sparse = True
    with pytest.raises(ValueError, match="propagation_index"):
        net({**given, "propagation_index": entries[0] + 7})
    with pytest.raises(ValueError, match="propagation_values"):
        net({**given, "propagation_values": entries[1][:1]})


def test_critic_no_tasks_works():
    net = critic()
    obs = global_obs(2, 3, 0)
    values = net(obs)
    assert values.shape == (2, 3) and torch.isfinite(values).all()
    net.sparse = False
    assert_close(net(obs), values)


# ----------------------------------------------------------------------------- benchmark
def benchmark(num_agents: int = 60, repeats: int = 500) -> float:
    """p50 latency (ms) of one actor forward, one env of ``num_agents`` agents, 1 thread."""
    import time

    torch.set_num_threads(1)
    cfg = ScenarioConfig(num_agents=num_agents)
    env = SwarmEnv(cfg, num_envs=1, seed=0)
    obs = env.reset()
    for _ in range(100):
        obs, _, _, _ = env.step(torch.zeros(1, num_agents, dtype=torch.long))
    net = make_actor(ActorConfig(), cfg).eval()
    times = []
    with torch.inference_mode():
        state = net.initial_state(1, num_agents)
        _, state, _ = net(obs, state)
        for _ in range(repeats):
            start = time.perf_counter()
            net(obs, state)
            times.append(time.perf_counter() - start)
    times.sort()
    k = obs["task_mask"].shape[-1]
    p50 = 1e3 * times[len(times) // 2]
    print(
        f"actor forward, N={num_agents}, K={k}: p50 {p50:.3f} ms, "
        f"p90 {1e3 * times[int(0.9 * len(times))]:.3f} ms"
    )
    return p50


if __name__ == "__main__":
    benchmark()


def test_prior_makes_least_slack_the_most_likely_action() -> None:
    # ActorConfig.prior adds a logit bonus to least-slack's action (policies/greedy.py): with
    # a bonus far above the untrained network's logits the argmax is the rule's action at
    # every decision, whatever the network; with slack inputs too, and at another v_max
    from stagrl.policies import make_policy

    torch.manual_seed(0)
    for cfg, changes, name in [
        (ScenarioConfig(num_agents=30), {"prior": 100.0}, "least-slack"),
        (ScenarioConfig(num_agents=30, v_max=12.0), {"prior": 100.0, "slack": True}, "least-slack"),
        (ScenarioConfig(num_agents=30), {"prior": 100.0, "prior_yield": True}, "least-slack-yield"),
        # with the clock, over a whole short episode: the prior is least-slack-finish's
        (
            ScenarioConfig(num_agents=30, horizon=80),
            {"prior": 100.0, "prior_yield": True, "finish": True},
            "least-slack-finish",
        ),
    ]:
        net = make_actor(ActorConfig(**changes), cfg)
        env, rule = SwarmEnv(cfg, num_envs=4, seed=5), make_policy(name, cfg)
        obs = env.reset()
        state = net.initial_state(4, cfg.num_agents)
        decisions = 0
        for _ in range(80):
            with torch.no_grad():
                logits, state, _ = net(obs, state)
            action = rule.act(obs)
            choice = obs["free"] & (obs["action_mask"].sum(-1) > 1)
            assert torch.equal(logits.argmax(-1)[choice], action[choice])
            decisions += int(choice.sum())
            obs, _, _, _ = env.step(action)
        assert decisions > 100


def test_prior_and_slack_change_logits_only_as_stated() -> None:
    # prior = b adds exactly b to one legal logit of each row with a choice; slack inputs
    # change the pointer and nothing else of the state
    torch.manual_seed(0)
    cfg = ScenarioConfig(num_agents=30)
    env = SwarmEnv(cfg, num_envs=2, seed=1)
    obs = env.reset()
    for _ in range(30):
        obs, _, _, _ = env.step(torch.zeros(2, 30, dtype=torch.long))
    base = make_actor(ActorConfig(), cfg)
    with_prior = make_actor(ActorConfig(prior=2.5), cfg)
    with_prior.load_state_dict(base.state_dict())
    with torch.no_grad():
        a, sa, _ = base(obs, base.initial_state(2, 30))
        b, sb, _ = with_prior(obs, with_prior.initial_state(2, 30))
    choice = obs["free"] & (obs["action_mask"].sum(-1) > 1)
    assert choice.sum() > 0
    diff = (b - a)[choice]
    assert_close(diff.sum(-1), torch.full((int(choice.sum()),), 2.5))
    assert ((diff.abs() > 1e-4).sum(-1) == 1).all()
    assert torch.equal(a[~choice], b[~choice])
    assert_close(sa["gru"], sb["gru"])
    slack = make_actor(ActorConfig(slack=True), cfg)
    assert slack.key[0].in_features == base.key[0].in_features + 2
    with torch.no_grad():
        c, sc, _ = slack(obs, slack.initial_state(2, 30))
    assert torch.isfinite(c).all() and (c[~choice] == a[~choice]).all()


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"gate": False},
        {"masking": False, "pad_width": 6},
        {"intent": False},
        {"prior": 2.0, "slack": True},
    ],
)
def test_bucketed_forward_equals_one_padded_batch(changes) -> None:
    # forward() runs large batches in buckets by observed-task count; the outputs and the
    # state equal those of the single padded batch, step after step
    from stagrl.models.stgga import BUCKET_MIN_ROWS
    from stagrl.policies import make_policy

    torch.manual_seed(0)
    net = STGGAActor(ActorConfig(**changes))
    cfg = ScenarioConfig(num_agents=30)
    e = -(-BUCKET_MIN_ROWS // cfg.num_agents)
    env, greedy = SwarmEnv(cfg, num_envs=e, seed=3), make_policy("greedy", cfg)
    obs = env.reset()
    greedy.reset(e)
    s1, s2 = net.initial_state(e, 30), net.initial_state(e, 30)
    reset = torch.ones(e, dtype=torch.bool)
    for _ in range(60):
        with torch.no_grad():
            l1, s1, x1 = net(obs, s1, reset)
            l2, s2, x2 = net._forward(obs, s2, reset)
        assert_close(l1, l2)
        assert torch.equal(s1["gate_ids"], s2["gate_ids"])
        for key in ("gru", "gate"):
            assert_close(s1[key], s2[key])
        for key in ("attention", "gate_scale", "gate"):
            assert_close(x1[key], x2[key])
        obs, _, _, _ = env.step(greedy.act(obs))
        reset = torch.zeros(e, dtype=torch.bool)


def test_yield_claimed_masks_every_claimed_slot() -> None:
    # ActorConfig.yield_claimed: a slot a heard agent is flying to is never an action (two
    # free agents may still pick one new task in the same step: that is not masked)
    torch.manual_seed(1)
    cfg = ScenarioConfig(num_agents=30)
    net = make_actor(ActorConfig(yield_claimed=True), cfg)
    masked = 0

    def act(obs, logits):
        nonlocal masked
        claimed = (obs["claims"][..., 0] > 0) & obs["task_mask"]
        assert (logits[..., 1:][claimed] == MASKED_LOGIT).all()
        masked += int((claimed & obs["free"].unsqueeze(-1)).sum())
        action = Categorical(logits=logits).sample()
        if claimed.shape[-1]:
            picked = chosen_slot({"claimed": claimed}, "claimed", action)
            assert not bool((picked & obs["free"]).any())
        return action

    roll_actor(net, SwarmEnv(cfg, num_envs=4, seed=9), 120, act)
    assert masked > 0


def _packed_against_reference(actor, cfg, e, steps, seed) -> int:
    """Steps ``e`` episodes with the reference forward's argmax; at every step the packed
    inference step's logits equal the reference's within 1e-4 with the same argmax.
    Returns the number of decisions compared (agents with a choice)."""
    from stagrl.models.stgga_packed import PackedSTGGA
    from stagrl.policies.learned import ActorPolicy

    env_cfg = ActorPolicy(cfg, actor).env_config(cfg)
    env = SwarmEnv(env_cfg, num_envs=e, seed=seed)
    packed = PackedSTGGA(actor)
    obs = env.reset()
    ref_state, state = (
        actor.initial_state(e, cfg.num_agents),
        packed.initial_state(e, cfg.num_agents),
    )
    decisions = 0
    for _ in range(steps):
        with torch.no_grad():
            ref, ref_state, _ = actor(obs, ref_state)
            logits, state = packed.step(obs, state)
        assert_close(logits, ref, atol=1e-4, rtol=0)
        choice = (ref > MASKED_LOGIT / 2).sum(-1) > 1  # [E, N]
        assert torch.equal(logits.argmax(-1)[choice], ref.argmax(-1)[choice])
        assert_close(state["gru"], ref_state["gru"], atol=1e-5, rtol=0)
        decisions += int(choice.sum())
        obs, _, done, _ = env.step(ref.argmax(-1))
        if bool(done.all()):
            break
    return decisions


@pytest.mark.parametrize("name", ["stagrl-complete", "stagrl-paper"])
def test_packed_step_keeps_the_shipped_checkpoints_decisions(name) -> None:
    # the packed inference step (models/stgga_packed.py) against the reference forward on
    # whole evaluation episodes of a shipped checkpoint: every logit within 1e-4, the
    # same greedy action for every agent with a choice, the same GRU state
    from stagrl.policies import make_policy

    cfg = ScenarioConfig(num_agents=30, arrival_rate=0.6)
    actor = make_policy(name, cfg).actor
    assert _packed_against_reference(actor, cfg, e=3, steps=300, seed=1_000_000) > 200


@pytest.mark.parametrize(
    "changes",
    [
        {"gate": False},
        {"edge_features": False},
        {"intent": False},
        {"relay": True, "prior": 2.0, "slack": True, "finish": True, "commit": True,
         "prior_reach": 600.0, "prior_flight_weight": 2.0, "yield_claimed": True},
    ],
)  # fmt: skip
def test_packed_step_equals_reference_for_every_switch(changes) -> None:
    torch.manual_seed(1)
    cfg = ScenarioConfig(num_agents=12, arrival_rate=0.6)
    if changes.get("relay"):
        cfg = cfg.replace(relay_hops=1, relay_claims=True)
    actor = STGGAActor(ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16, **changes))
    with torch.no_grad():  # a trained-like scale, so that the gate and the head matter
        for p in actor.parameters():
            p.mul_(4.0)
    assert _packed_against_reference(actor.eval(), cfg, e=4, steps=120, seed=5) > 100


def test_packed_step_refuses_the_zero_padding_ablation() -> None:
    from stagrl.models.stgga_packed import PackedSTGGA
    from stagrl.policies.learned import ActorPolicy

    actor = STGGAActor(ActorConfig(masking=False, pad_width=4))
    with pytest.raises(ValueError, match="masking"):
        PackedSTGGA(actor)
    assert not ActorPolicy(ScenarioConfig(), actor).packed  # falls back to the reference


def test_packed_replay_has_the_reference_logits_and_gradients() -> None:
    # the PPO update replays stored decisions through PackedSTGGA.replay: the same logits
    # and the same gradients as the reference forward from the same stored states
    from stagrl.algorithms.ppo import log_prob_entropy
    from stagrl.models.stgga_packed import PackedSTGGA

    torch.manual_seed(2)
    cfg = ScenarioConfig(num_agents=10, arrival_rate=0.8).replace(relay_hops=1, relay_claims=True)
    changes = {"relay": True, "prior": 2.0, "slack": True, "finish": True, "commit": True,
               "prior_reach": 600.0, "prior_flight_weight": 2.0, "yield_claimed": True}  # fmt: skip
    actor = STGGAActor(ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16, **changes))
    env = SwarmEnv(cfg, num_envs=3, seed=4)
    obs, state = env.reset(), actor.initial_state(3, 10)
    for _ in range(40):  # a state with remembered gates
        with torch.no_grad():
            logits, state, _ = actor(obs, state)
        obs, _, _, _ = env.step(logits.argmax(-1))
    from stagrl.env.observation import LOCAL_KEYS

    rows = {k: obs[k].reshape(30, 1, *obs[k].shape[2:]) for k in LOCAL_KEYS if k in obs}
    states = {k: v.reshape(30, 1, *v.shape[2:]) for k, v in state.items()}
    resets = torch.zeros(30, dtype=torch.bool)
    resets[:3] = True
    actions = torch.multinomial(torch.softmax(logits.reshape(30, -1), -1), 1)
    grads, outs = [], []
    for replay in (
        lambda: actor(rows, states, resets)[0],
        lambda: PackedSTGGA(actor, differentiable=True).replay(rows, states, resets),
    ):
        actor.zero_grad()
        out = replay()
        logp, ent = log_prob_entropy(out, actions)
        (logp.sum() + ent.sum()).backward()
        grads.append([p.grad.clone() for p in actor.parameters()])
        outs.append(out.detach())
    assert_close(outs[1], outs[0], atol=1e-4, rtol=0)
    for ref, got in zip(*grads, strict=True):
        assert_close(got, ref, atol=1e-4, rtol=1e-3)
