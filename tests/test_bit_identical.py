"""Existing allocators' numbers are bit-identical to those before the availability-aware
allocators and the optional ``service_intent`` observation were added, and turning that
observation on changes nothing but the new key."""

from __future__ import annotations

import pytest
import torch

from stagrl import ScenarioConfig, SwarmEnv
from stagrl.experiments.evaluate import run_episodes
from stagrl.policies import make_policy

CFG = ScenarioConfig(num_agents=12, arrival_rate=0.6, horizon=150)
METRICS = ("tcr", "art", "acr", "return")

# float.hex() of each per-episode metric, episodes 1000000..1000005 (clairvoyant: ..02),
# computed with the code before `hungarian-eta`, `rolling-vrptw`, `greedy-eta` and
# ScenarioConfig.service_intent existed
GOLDEN = {
    "greedy": {
        "tcr": [
            "0x1.31e1e1e1e1e1ep+5",
            "0x1.4834834834835p+5",
            "0x1.3bca1af286bcap+5",
            "0x1.11af286bca1afp+6",
            "0x1.8318c6318c632p+5",
            "0x1.371c71c71c71cp+5",
        ],
        "art": [
            "0x1.f13b13b13b13bp+3",
            "0x1.6800000000000p+4",
            "0x1.f333333333333p+3",
            "0x1.1000000000000p+4",
            "0x1.5555555555555p+4",
            "0x1.936db6db6db6ep+4",
        ],
        "acr": [
            "0x1.8d264f0cc5044p+5",
            "0x1.0483483483483p+5",
            "0x1.2acb90f6bf3aap+4",
            "0x1.129663b24547dp+3",
            "0x1.80cf6474a881ap+4",
            "0x1.09cc4cb773e8ap+4",
        ],
        "return": [
            "0x1.09d2017af8000p+4",
            "0x1.5d1c2ad030000p+4",
            "0x1.22d9d33a40000p+4",
            "0x1.a3cd625218000p+4",
            "0x1.03f957d1c8000p+4",
            "0x1.136c5a76c0000p+4",
        ],
    },
    "greedy-intent": {
        "tcr": [
            "0x1.3b26c9b26c9b2p+5",
            "0x1.4000000000000p+5",
            "0x1.4834834834835p+5",
            "0x1.11af286bca1afp+6",
            "0x1.9000000000000p+5",
            "0x1.371c71c71c71cp+5",
        ],
        "art": [
            "0x1.e4ec4ec4ec4ecp+3",
            "0x1.3500000000000p+4",
            "0x1.1c00000000000p+4",
            "0x1.0c4ec4ec4ec4fp+4",
            "0x1.5888888888889p+4",
            "0x1.9124924924925p+4",
        ],
        "acr": [
            "0x0.0p+0",
            "0x0.0p+0",
            "0x1.112bb512bb513p+2",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
        ],
        "return": [
            "0x1.1abafed160000p+4",
            "0x1.81d60519c8000p+4",
            "0x1.298be50bd8000p+4",
            "0x1.8744001ef0000p+4",
            "0x1.1c4fed6b10000p+4",
            "0x1.1f26ae65d8000p+4",
        ],
    },
    "hungarian": {
        "tcr": [
            "0x1.4000000000000p+5",
            "0x1.1914c1bacf915p+5",
            "0x1.2eb3e45306eb4p+5",
            "0x1.3a49249249249p+6",
            "0x1.56db6db6db6dbp+5",
            "0x1.4000000000000p+5",
        ],
        "art": [
            "0x1.b6db6db6db6dbp+4",
            "0x1.8c4ec4ec4ec4fp+4",
            "0x1.8a49249249249p+4",
            "0x1.9e8ba2e8ba2e9p+4",
            "0x1.4400000000000p+4",
            "0x1.7800000000000p+4",
        ],
        "acr": [
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
        ],
        "return": [
            "0x1.3e8f060630000p+3",
            "0x1.8c17b608a0000p+2",
            "0x1.b381912320000p+3",
            "0x1.6baf079778000p+4",
            "0x1.6d1db4f330000p+3",
            "0x1.6d7aaac4a0000p+3",
        ],
    },
    "hungarian-dl": {
        "tcr": [
            "0x1.4000000000000p+5",
            "0x1.638e38e38e38ep+5",
            "0x1.3bca1af286bcap+5",
            "0x1.371c71c71c71cp+6",
            "0x1.8234f72c234f7p+5",
            "0x1.8492492492492p+5",
        ],
        "art": [
            "0x1.3249249249249p+4",
            "0x1.ad00000000000p+4",
            "0x1.4bbbbbbbbbbbcp+4",
            "0x1.3edb6db6db6dbp+4",
            "0x1.4db6db6db6db7p+4",
            "0x1.9d2d2d2d2d2d3p+4",
        ],
        "acr": [
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
        ],
        "return": [
            "0x1.93aeda5a60000p+3",
            "0x1.f26ec056b0000p+3",
            "0x1.db7462ad90000p+3",
            "0x1.f48b072278000p+4",
            "0x1.f0f37dce70000p+3",
            "0x1.7d9eb181e0000p+4",
        ],
    },
    "cbba": {
        "tcr": [
            "0x1.3b26c9b26c9b2p+5",
            "0x1.4000000000000p+5",
            "0x1.4834834834835p+5",
            "0x1.11af286bca1afp+6",
            "0x1.9000000000000p+5",
            "0x1.371c71c71c71cp+5",
        ],
        "art": [
            "0x1.db13b13b13b14p+3",
            "0x1.3500000000000p+4",
            "0x1.1c00000000000p+4",
            "0x1.0c4ec4ec4ec4fp+4",
            "0x1.5888888888889p+4",
            "0x1.9124924924925p+4",
        ],
        "acr": [
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
        ],
        "return": [
            "0x1.03e798da80000p+4",
            "0x1.82349d3888000p+4",
            "0x1.2966de43d8000p+4",
            "0x1.8744001ef0000p+4",
            "0x1.1c4fed6b10000p+4",
            "0x1.1f23356038000p+4",
        ],
    },
    "clairvoyant": {
        "tcr": [
            "0x1.9dcb08d3dcb09p+5",
            "0x1.4969696969697p+5",
            "0x1.59f22983759f2p+5",
        ],
        "art": [
            "0x1.f777777777777p+2",
            "0x1.0492492492492p+3",
            "0x1.1200000000000p+3",
        ],
        "acr": [
            "0x0.0p+0",
            "0x0.0p+0",
            "0x0.0p+0",
        ],
        "return": [
            "0x1.931b831eb8000p+4",
            "0x1.5f68d7a140000p+4",
            "0x1.67f30205b8000p+4",
        ],
    },
}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_existing_allocators_are_bit_identical(name: str) -> None:
    kwargs = {"workers": 1, "progress": False} if name == "clairvoyant" else {}
    episodes = len(GOLDEN[name]["tcr"])
    policy = make_policy(name, CFG, **kwargs)
    got = run_episodes(policy, CFG, episodes, 1_000_000, num_envs=episodes, progress=False)
    for key in METRICS:
        assert [float(x).hex() for x in got[key]] == GOLDEN[name][key], key


def test_service_intent_adds_one_key_and_changes_nothing_else() -> None:
    envs = [SwarmEnv(CFG.replace(service_intent=on), num_envs=3, seed=7) for on in (False, True)]
    obs = [env.reset() for env in envs]
    policy = make_policy("greedy-intent", CFG)
    for _ in range(CFG.horizon):
        assert set(obs[1]) - set(obs[0]) == {"service_intent"}
        for key, value in obs[0].items():
            assert torch.equal(value, obs[1][key]), key
        actions = policy.act(obs[0])
        steps = [env.step(actions) for env in envs]
        obs = [s[0] for s in steps]
        assert torch.equal(steps[0][1], steps[1][1])
    for key, value in steps[0][3]["episode"].items():
        assert torch.equal(value, steps[1][3]["episode"][key]), key
