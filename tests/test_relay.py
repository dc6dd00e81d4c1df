"""Relayed information (ours, ``ScenarioConfig.relay_hops``): relayed tasks appear exactly
when an agent within ``comm_radius`` hops observes them, the kernels agree with the torch
reference, and the option changes nothing else (no dynamics, no own slot)."""

import math

import pytest
import torch
from conftest import SMALL, chosen_slot, random_actions, roll_actor
from torch.testing import assert_close

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.env import observation as ob
from stagrl.models import ActorConfig, make_actor
from stagrl.policies import make_policy

BACKENDS = ["torch", "numba"] if ob._kernels is not None else ["torch"]


def graphs(agents, tasks, hops, backend, obs_radius=400.0, comm_radius=800.0, cap=None):
    """``local_graphs`` on one env with agents and unserved tasks at hand-made positions
    (task ids = their index)."""
    pos = torch.tensor([agents], dtype=torch.float32)  # [1, N, 2]
    upos = torch.tensor([tasks], dtype=torch.float32).view(1, len(tasks), 2)  # [1, U, 2]
    u = upos.shape[1]
    uvalid = torch.ones(1, u, dtype=torch.bool)
    ucol = torch.arange(u).unsqueeze(0)
    gpos = torch.cat([upos, torch.zeros(1, 1, 2)], 1)  # [1, U+1, 2]; row U = padding
    gfeat = torch.zeros(1, u + 1, ob.GLOBAL_TASK_FEATURES)
    gfeat[0, :u, 0:2] = upos[0] / 2000.0
    gid = torch.cat([torch.arange(u), torch.tensor([-1])]).unsqueeze(0)
    return ob.local_graphs(
        pos, upos, uvalid, ucol, gfeat, gpos, gid, obs_radius, cap, backend, comm_radius, hops
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_relayed_exactly_when_a_heard_neighbour_observes(backend):
    """On a line: agent 0 at 0 m sees task 0 (at -300 m). Agent 1 at 700 m (heard by 0)
    sees task 1 (1000 m); agent 2 at 1500 m (1500 m from agent 0: not heard; 800 m from
    agent 1: heard by it) sees task 2 (1800 m). Task 3 (at 3000 m) is seen by nobody."""
    agents = [[0.0, 0.0], [700.0, 0.0], [1500.0, 0.0]]
    tasks = [[-300.0, 0.0], [1000.0, 0.0], [1800.0, 0.0], [3000.0, 0.0]]
    tasks_, edges, mask, tid, relayed, counts = graphs(agents, tasks, 0, backend)
    assert not relayed.any()
    assert [tid[0, i][mask[0, i]].tolist() for i in range(3)] == [[0], [1], [2]]
    # one hop: agent 0 hears agent 1 only -> task 1; agent 1 hears 0 and 2 -> tasks 0
    # (1000 m) and 2 (1100 m); agent 2 hears 1 -> task 1
    tasks_, edges, mask, tid, relayed, counts = graphs(agents, tasks, 1, backend)
    rows = [(tid[0, i][mask[0, i]].tolist(), relayed[0, i][mask[0, i]].tolist()) for i in range(3)]
    assert rows[0] == ([0, 1], [False, True])
    assert rows[1] == ([1, 0, 2], [False, True, True])
    assert rows[2] == ([2, 1], [False, True])
    assert counts[0].tolist() == [2, 3, 2]
    # edge features of a relayed slot are from the agent itself: d / R_obs = 1000 / 400 > 1
    assert_close(edges[0, 0, 1], torch.tensor([-1.0, 0.0, 2.5]), atol=1e-5, rtol=0)
    # two hops: agent 0 now hears agent 2 through agent 1 -> task 2 at 1800 m as well
    tasks_, edges, mask, tid, relayed, counts = graphs(agents, tasks, 2, backend)
    assert tid[0, 0][mask[0, 0]].tolist() == [0, 1, 2]
    assert relayed[0, 0][mask[0, 0]].tolist() == [False, True, True]
    assert 3 not in tid.tolist()[0][0] + tid.tolist()[0][1] + tid.tolist()[0][2]
    # the cap keeps the nearest: the own task first
    tasks_, edges, mask, tid, relayed, counts = graphs(agents, tasks, 2, backend, cap=1)
    assert tid[0, 0].tolist() == [0] and not relayed.any() and counts[0, 0] == 3


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_relay_beyond_comm_radius(backend):
    # agent 1 is 801 m away: what it sees is never relayed to agent 0, at any hop count
    agents = [[0.0, 0.0], [801.0, 0.0]]
    tasks = [[100.0, 0.0], [1100.0, 0.0]]
    for hops in (1, 3):
        _, _, mask, tid, relayed, _ = graphs(agents, tasks, hops, backend)
        assert tid[0, 0][mask[0, 0]].tolist() == [0]
        assert tid[0, 1][mask[0, 1]].tolist() == [1]
        assert not relayed.any()


def brute_force(pos, upos, obs_radius, comm_radius, hops):
    """Set of (own, relayed) task columns per agent, by plain Python loops."""
    n, u = len(pos), len(upos)

    def d2(a, b):
        return (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2

    own = [{t for t in range(u) if math.sqrt(d2(pos[i], upos[t])) <= obs_radius} for i in range(n)]
    out = []
    for i in range(n):
        reached, frontier = {i}, {i}
        for _ in range(hops):
            frontier = {
                b for a in frontier for b in range(n)
                if b not in reached and d2(pos[a], pos[b]) <= comm_radius**2
            }  # fmt: skip
            reached |= frontier
        heard = set().union(*(own[j] for j in reached - {i})) if len(reached) > 1 else set()
        out.append((own[i], heard - own[i]))
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("hops", [1, 2])
def test_relayed_sets_match_brute_force(backend, hops):
    gen = torch.Generator().manual_seed(5)
    for trial in range(20):
        n, u = 8, 25
        agents = (torch.rand(n, 2, generator=gen) * 2000).round().tolist()
        tasks = (torch.rand(u, 2, generator=gen) * 2000).round().tolist()
        _, edges, mask, tid, relayed, counts = graphs(agents, tasks, hops, backend)
        expect = brute_force(agents, tasks, 400.0, 800.0, hops)
        for i, (own, heard) in enumerate(expect):
            got = tid[0, i][mask[0, i]].tolist()
            flag = relayed[0, i][mask[0, i]].tolist()
            assert {t for t, r in zip(got, flag, strict=True) if not r} == own, (trial, i)
            assert {t for t, r in zip(got, flag, strict=True) if r} == heard, (trial, i)
            assert flag == sorted(flag)  # own tasks first
            d = edges[0, i, : len(got), 2].tolist()
            assert d == sorted(d)  # nearest first overall
            assert int(counts[0, i]) == len(own) + len(heard)


@pytest.mark.parametrize("hops", [1, 2])
def test_whole_episodes_backends_agree_with_relay(hops):
    pytest.importorskip("numba")
    cfg = SMALL.replace(relay_hops=hops, comm_radius=600.0)
    envs = {b: SwarmEnv(cfg, num_envs=3, seed=4, backend=b) for b in ("numba", "torch")}
    obs = {b: env.reset() for b, env in envs.items()}
    gen = torch.Generator().manual_seed(2)
    relayed = 0
    for _ in range(cfg.horizon):
        act = random_actions(obs["torch"], gen)
        out = {b: env.step(act) for b, env in envs.items()}
        obs = {b: o[0] for b, o in out.items()}
        for key in ("task_mask", "task_id", "relayed", "action_mask", "free", "target"):
            assert torch.equal(obs["numba"][key], obs["torch"][key]), key
        for key in ("tasks", "edges", "claims"):
            assert torch.allclose(obs["numba"][key], obs["torch"][key], atol=1e-4), key
        assert torch.allclose(out["numba"][1], out["torch"][1], atol=1e-4)
        relayed += int(obs["numba"]["relayed"].sum())
    assert relayed > 0


def test_relay_changes_no_own_slot_and_no_dynamics():
    """With relay on, the own slots are the relay-off observation's (a prefix) and the
    same actions give the same episode: the option is observation-only."""
    cfg = SMALL
    envs = [SwarmEnv(cfg.replace(relay_hops=h), num_envs=3, seed=11) for h in (0, 1)]
    obs = [env.reset() for env in envs]
    policy = make_policy("greedy-intent", cfg)
    for _ in range(cfg.horizon):
        off, on = obs
        assert not off["relayed"].any()
        k = off["task_mask"].shape[-1]
        own = on["task_mask"] & ~on["relayed"]
        assert torch.equal(own[..., :k], off["task_mask"]) and not own[..., k:].any()
        for key in ("tasks", "edges", "task_id"):
            assert torch.equal(on[key][:, :, :k][off["task_mask"]], off[key][off["task_mask"]])
        for key in ("agent", "free", "target", "in_service", "global_tasks", "global_target"):
            assert torch.equal(on[key], off[key]), key
        actions = policy.act(off)  # slots of the relay-off view: the same tasks in both
        steps = [env.step(actions) for env in envs]
        obs = [s[0] for s in steps]
        assert torch.equal(steps[0][1], steps[1][1])
    for key, value in steps[0][3]["episode"].items():
        assert torch.equal(value, steps[1][3]["episode"][key]), key


def test_agent_may_commit_to_a_relayed_task():
    cfg = SMALL.replace(relay_hops=1)
    env = SwarmEnv(cfg, num_envs=4, seed=3)
    obs = env.reset()
    for _ in range(cfg.horizon):
        pick = obs["relayed"] & obs["free"].unsqueeze(-1)  # [E, N, K]
        if bool(pick.any()):
            e, i, s = (int(v) for v in pick.nonzero()[0])
            actions = torch.zeros(4, cfg.num_agents, dtype=torch.long)
            actions[e, i] = s + 1
            task = int(obs["task_id"][e, i, s])
            obs, *_ = env.step(actions)
            assert int(env.target[e, i]) == task
            return
        obs, *_ = env.step(torch.zeros(4, cfg.num_agents, dtype=torch.long))
    pytest.fail("no relayed task seen")


@pytest.mark.parametrize("value", [-1, 1.5, True, "1"])
def test_invalid_relay_hops(value):
    with pytest.raises(ValueError, match="relay_hops"):
        ScenarioConfig(relay_hops=value)


def test_actor_relay_flag_is_option_gated():
    base = ActorConfig(hidden=16, heads=2, head_dim=8, gru_hidden=16)
    off = make_actor(base, SMALL)
    on = make_actor(base.replace(relay=True), SMALL)
    shapes = {k: tuple(v.shape) for k, v in off.state_dict().items()}
    assert shapes["w_e.weight"] == (16, ob.EDGE_FEATURES)  # shipped checkpoints load
    assert tuple(on.state_dict()["w_e.weight"].shape) == (16, ob.EDGE_FEATURES + 1)
    with pytest.raises(ValueError, match="relay needs edge_features"):
        base.replace(relay=True, edge_features=False)
    env = SwarmEnv(SMALL.replace(relay_hops=1), num_envs=2, seed=3)
    obs = env.reset()
    for _ in range(40):
        obs, *_ = env.step(make_policy("greedy", SMALL).act(obs))
    assert obs["relayed"].any()
    obs = {k: v for k, v in obs.items() if k != "free"}  # every row with a choice decides
    logits = on(obs, on.initial_state(2, SMALL.num_agents))[0]
    flipped = {**obs, "relayed": obs["relayed"] ^ obs["task_mask"]}
    other = on(flipped, on.initial_state(2, SMALL.num_agents))[0]
    assert torch.isfinite(logits).all() and not torch.allclose(logits, other)
    # the actor without the option never reads the key
    bare = {k: v for k, v in obs.items() if k != "relayed"}
    state = off.initial_state(2, SMALL.num_agents)
    assert_close(off(bare, state)[0], off(obs, state)[0])


def test_prior_with_relay_is_least_slack_on_the_own_slots():
    # with relay, the least-slack prior gives its bonus to the rule's action among the
    # agent's own slots only: relayed tasks are the network's to take
    from stagrl.env.rules import Kinematics, intent_lost, least_slack_slot, slack_seconds

    cfg = ScenarioConfig(num_agents=30, relay_hops=1)
    net = make_actor(ActorConfig(relay=True, prior=100.0), cfg)
    rule = make_policy("least-slack", cfg)
    differs = 0

    def act(obs, logits):
        nonlocal differs
        own = obs["task_mask"] & ~obs["relayed"] & ~intent_lost(obs["claims"])
        slack = slack_seconds(obs["tasks"], obs["edges"], Kinematics.of(cfg))
        want = least_slack_slot(own, slack)
        choice = obs["free"] & (obs["action_mask"].sum(-1) > 1)
        assert torch.equal(logits.argmax(-1)[choice], want[choice])
        differs += int((rule.act(obs) != want)[choice].sum())
        return want

    roll_actor(net, SwarmEnv(cfg, num_envs=3, seed=4), 60, act)
    assert differs > 0  # the rule on every slot would take relayed tasks sometimes


def test_least_slack_reach_takes_relayed_tasks_within_reach_only():
    # least-slack-reach: least-slack-finish on the own slots and the relayed ones within
    # `reach` metres; reach 0 is the rule on the own slots, an unbounded reach the rule on
    # every slot, and the env gets one hop of relay where the scenario has none
    from stagrl.policies.base import OwnSlotsPolicy

    cfg = ScenarioConfig(num_agents=30, relay_hops=1, relay_claims=True)
    assert make_policy("least-slack-reach", ScenarioConfig()).env_config(ScenarioConfig()) == (
        ScenarioConfig(relay_hops=1, relay_claims=True)
    )
    assert make_policy("least-slack-reach", cfg).env_config(cfg) == cfg
    rule = make_policy("least-slack-reach", cfg)
    own = OwnSlotsPolicy(make_policy("least-slack-finish", cfg))
    every = make_policy("least-slack-finish", cfg)
    env = SwarmEnv(cfg, num_envs=3, seed=5)
    obs = env.reset()
    near_relayed = 0
    for _ in range(80):
        action = rule.act(obs)
        zero = make_policy("least-slack-reach", cfg, reach=0.0).act(obs)
        wide = make_policy("least-slack-reach", cfg, reach=1e9).act(obs)
        assert torch.equal(zero, own.act(obs)) and torch.equal(wide, every.act(obs))
        relayed = chosen_slot(obs, "relayed", action) & obs["free"]
        slot = (action - 1).clamp(min=0).unsqueeze(-1)
        dist = obs["edges"][..., 2].gather(-1, slot).squeeze(-1) * cfg.obs_radius
        assert not (relayed & (dist > 600.0)).any()
        near_relayed += int(relayed.sum())
        obs, *_ = env.step(action)
    assert near_relayed > 0
    with pytest.raises(ValueError, match="reach must be"):
        make_policy("least-slack-reach", cfg, reach=-1.0)


# a large prior on the finish family's actor: it acts as the prior's rule
_FOLLOWS_REACH = dict(relay=True, prior=100.0, prior_yield=True, yield_claimed=True, finish=True)


def _actor_follows(actor: ActorConfig, cfg: ScenarioConfig, rule, steps: int, seed: int, count):
    """Rolls ``actor`` over ``steps`` steps (the env acts ``rule``'s actions) and checks that
    its argmax is ``rule``'s action on every row with a choice; returns the sum of
    ``count(obs, action)`` over those rows."""
    total = 0

    def act(obs, logits):
        nonlocal total
        want = rule.act(obs)
        choice = obs["free"] & (obs["action_mask"].sum(-1) > 1)
        assert torch.equal(logits.argmax(-1)[choice], want[choice])
        total += int(count(obs, want)[choice].sum())
        return want

    roll_actor(make_actor(actor, cfg), SwarmEnv(cfg, num_envs=3, seed=seed), steps, act)
    return total


def test_prior_reach_is_least_slack_reach():
    # ActorConfig.prior_reach: the prior's bonus goes to least-slack-reach's action, so a
    # large prior makes the actor act as the rule on every row with a choice
    cfg = ScenarioConfig(num_agents=30, relay_hops=1, relay_claims=True)
    actor = ActorConfig(**_FOLLOWS_REACH, prior_reach=600.0)
    rule = make_policy("least-slack-reach", cfg)
    relayed = _actor_follows(actor, cfg, rule, 80, 4, lambda o, a: chosen_slot(o, "relayed", a))
    assert relayed > 0
    with pytest.raises(ValueError, match="prior_reach needs relay"):
        ActorConfig(prior=2.0, prior_reach=600.0)


def test_own_slots_teacher_is_the_rule_without_the_relayed_slots():
    # PPOConfig.bc_relayed = False: the imitation teacher sees only the agent's own slots,
    # so it takes exactly the action the least-slack prior favours (and never a relayed slot)
    from stagrl.env.rules import Kinematics, intent_lost, least_slack_slot, slack_seconds
    from stagrl.policies.base import OwnSlotsPolicy

    cfg = ScenarioConfig(num_agents=30, relay_hops=1)
    env = SwarmEnv(cfg, num_envs=3, seed=6)
    rule = make_policy("least-slack", cfg)
    teacher = OwnSlotsPolicy(rule)
    obs = env.reset()
    differs = 0
    for _ in range(60):
        own = obs["task_mask"] & ~obs["relayed"] & ~intent_lost(obs["claims"])
        slack = slack_seconds(obs["tasks"], obs["edges"], Kinematics.of(cfg))
        action = teacher.act(obs)
        assert torch.equal(action, least_slack_slot(own, slack))
        differs += int((rule.act(obs) != action)[obs["free"]].sum())
        obs, *_ = env.step(action)
    assert differs > 0
    with pytest.raises(ValueError, match="not a local rule"):
        OwnSlotsPolicy(make_policy("hungarian-dl", cfg))


def test_relay_claims_count_the_claimants_the_relayers_hear():
    # ScenarioConfig.relay_claims: a relayed slot is claimed exactly when some agent j != i
    # within relay_hops + 1 hops flies to its task; own slots and every other key are as
    # without the option, and the dynamics are the same (same actions, same episode)
    cfg = ScenarioConfig(num_agents=30, relay_hops=1)
    plain = SwarmEnv(cfg, num_envs=2, seed=3)
    relay = SwarmEnv(cfg.replace(relay_claims=True), num_envs=2, seed=3)
    rule = make_policy("greedy-intent", cfg)
    a, b = plain.reset(), relay.reset()
    changed = checked = 0
    for _ in range(80):
        assert set(a) == set(b)
        for key in a:
            if key != "claims":
                assert torch.equal(a[key], b[key]), key
        own = ~a["relayed"]
        assert torch.equal(a["claims"][own], b["claims"][own])
        d = torch.cdist(relay.pos, relay.pos)
        link = (d <= cfg.comm_radius).float()
        reach = (((link + link @ link) > 0) & ~torch.eye(30, dtype=torch.bool)).tolist()
        target = b["target"].tolist()
        for e, i, s in b["relayed"].nonzero().tolist():
            task = int(b["task_id"][e, i, s])
            claimed = any(reach[e][i][j] and target[e][j] == task for j in range(30))
            assert bool(b["claims"][e, i, s, 0] > 0) == claimed
            checked += 1
        changed += int((a["claims"] != b["claims"]).any(-1).sum())
        action = rule.act(a)
        a, *_ = plain.step(action)
        b, *_ = relay.step(action)
    assert checked > 100 and changed > 0
    with pytest.raises(ValueError, match="relay_claims needs relay_hops"):
        ScenarioConfig(relay_claims=True)


def test_learned_policy_env_gets_each_relay_option_it_was_trained_with():
    # a checkpoint trained with relay_hops and relay_claims: its env_config adds both to a
    # scenario without relay, and relay_claims to one that already relays
    from stagrl.policies.learned import ActorPolicy

    trained = ScenarioConfig(num_agents=30, relay_hops=1, relay_claims=True)
    policy = ActorPolicy(trained, make_actor(ActorConfig(relay=True), trained))
    assert policy.env_config(ScenarioConfig(num_agents=30)) == trained
    assert policy.env_config(ScenarioConfig(num_agents=30, relay_hops=1)) == trained
    two = ScenarioConfig(num_agents=30, relay_hops=2)
    assert policy.env_config(two) == two.replace(relay_claims=True)
    plain = ActorPolicy(ScenarioConfig(num_agents=30), make_actor(ActorConfig(), trained))
    assert plain.env_config(trained) == trained


def test_least_cost_reach_ranks_by_slack_plus_weighted_flight():
    # least-cost-reach: of the reachable slots, the least slack + w x flight time; w = 0
    # is least-slack-reach exactly, and a prior with the same weight is the rule
    from stagrl.env.rules import least_slack_slot, slot_cost

    slack = torch.tensor([[10.0, 30.0, -1.0]])
    eta = torch.tensor([[40.0, 5.0, 0.0]])
    allowed = torch.ones(1, 3, dtype=torch.bool)
    assert least_slack_slot(allowed, slack).tolist() == [1]  # least slack: slot 0
    cost = slot_cost(slack, eta, 2.0)  # 90, 40, -1 (unreachable: never chosen)
    assert slot_cost(slack, eta, 0.0) is None
    assert least_slack_slot(allowed, slack, None, cost).tolist() == [2]
    cfg = ScenarioConfig(num_agents=30, relay_hops=1, relay_claims=True)
    env = SwarmEnv(cfg, num_envs=3, seed=5)
    obs = env.reset()
    differs = 0
    for _ in range(200):  # the two orders part once the tasks crowd (t > 150 s here)
        action = make_policy("least-cost-reach", cfg).act(obs)
        zero = make_policy("least-cost-reach", cfg, flight_weight=0.0).act(obs)
        assert torch.equal(zero, make_policy("least-slack-reach", cfg).act(obs))
        differs += int((action != zero)[obs["free"]].sum())
        obs, *_ = env.step(action)
    assert differs > 0
    with pytest.raises(ValueError, match="flight_weight must be"):
        make_policy("least-cost-reach", cfg, flight_weight=-1.0)
    actor = ActorConfig(**_FOLLOWS_REACH, prior_reach=600.0, prior_flight_weight=2.0)
    rule, plain = make_policy("least-cost-reach", cfg), make_policy("least-slack-reach", cfg)
    parted = _actor_follows(actor, cfg, rule, 200, 5, lambda o, a: plain.act(o) != a)
    assert parted > 0  # the prior followed least-cost-reach where least-slack-reach differs
    with pytest.raises(ValueError, match="prior_flight_weight needs a prior"):
        ActorConfig(prior_flight_weight=2.0)


def test_commit_removes_idle_exactly_where_the_rule_works():
    # ActorConfig.commit: with a small prior (the network's own logits matter), idle has
    # probability 0 on every row where least-cost-reach takes a slot, and stays legal (and
    # the same logits as without commit) where the rule idles
    cfg = ScenarioConfig(num_agents=30, relay_hops=1, relay_claims=True)
    base = dict(_FOLLOWS_REACH, prior=0.5, prior_reach=600.0, prior_flight_weight=2.0)
    torch.manual_seed(0)
    free_net = make_actor(ActorConfig(**base), cfg)
    net = make_actor(ActorConfig(**base, commit=True), cfg)
    net.load_state_dict(free_net.state_dict())
    rule = make_policy("least-cost-reach", cfg)
    env = SwarmEnv(cfg, num_envs=3, seed=7)
    obs = env.reset()
    states = [m.initial_state(3, cfg.num_agents) for m in (free_net, net)]
    works = rests = 0
    for _ in range(120):
        with torch.no_grad():
            (lf, states[0], _), (lc, states[1], _) = (
                m(obs, st) for m, st in zip((free_net, net), states, strict=True)
            )
        want = rule.act(obs)
        choice = obs["free"] & (obs["action_mask"].sum(-1) > 1)
        work, rest = choice & (want > 0), choice & (want == 0)
        assert (torch.softmax(lc, -1)[..., 0][work] == 0).all()
        assert torch.equal(lc[..., 1:][work], lf[..., 1:][work])
        assert torch.equal(lc[rest], lf[rest])
        works, rests = works + int(work.sum()), rests + int(rest.sum())
        obs, *_ = env.step(want)
    assert works > 0 and rests > 0
    with pytest.raises(ValueError, match="commit needs a prior"):
        ActorConfig(commit=True)


@pytest.mark.parametrize("margin", [0.0, 1000.0])
def test_retarget_rule_is_least_cost_reach_for_free_agents_and_local_when_switching(margin):
    # least-cost-reach-retarget: free agents get least-cost-reach's task; agents in service
    # are kept; a travelling agent moves only to a task of its own observation, and with a
    # margin beyond any cost only off a task a nearer heard agent flies to
    from stagrl.env import KEEP, RELEASE

    cfg = ScenarioConfig(num_agents=30, relay_hops=1, relay_claims=True)
    rule = make_policy("least-cost-reach", cfg)
    retarget = make_policy("least-cost-reach-retarget", cfg, margin=margin)
    assert retarget.mode == "global"
    env = SwarmEnv(cfg, num_envs=2, seed=11)
    obs = env.reset()
    switches = lost_moves = 0
    for _ in range(200):
        out = retarget.act(obs)  # [E, N] columns of obs["global_tasks"], RELEASE or KEEP
        if obs["global_task_id"].shape[1] == 0:  # no task yet
            assert torch.equal(out, torch.where(obs["free"], RELEASE, KEEP))
            obs, *_ = env.step_global(out)
            continue
        col = out.clamp_min(0)
        task = torch.where(out >= 0, obs["global_task_id"].gather(1, col), -1)
        pick = rule.act(obs)  # [E, N] slots, 0 = idle
        slot_task = obs["task_id"].gather(-1, (pick - 1).clamp_min(0).unsqueeze(-1))[..., 0]
        free = obs["free"]
        assert torch.equal(task[free], torch.where(pick > 0, slot_task, -1)[free])
        assert (out[free] != KEEP).all() and (out[obs["in_service"]] == KEEP).all()
        moved = ~free & ~obs["in_service"] & (out != KEEP)
        own = obs["task_id"] == obs["target"].unsqueeze(-1)  # [E, N, K]
        claims = obs["claims"]
        lost = (own & (claims[..., 0] > 0) & (claims[..., 1] > 0)).any(-1)
        seen = (obs["task_id"] == task.unsqueeze(-1)).any(-1)
        assert (seen | (out == RELEASE))[moved].all()  # a task it observes, or released
        assert (task != obs["target"])[moved].all()
        if margin >= 1000:
            assert lost[moved].all()
        switches += int(moved.sum())
        lost_moves += int((moved & lost).sum())
        obs, *_ = env.step_global(out)
    assert switches > lost_moves if margin == 0 else switches == lost_moves
    with pytest.raises(ValueError, match="margin must be"):
        make_policy("least-cost-reach-retarget", cfg, margin=-1.0)
