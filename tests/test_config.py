import dataclasses

import pytest

from stagrl import ScenarioConfig


def test_defaults_valid_and_roundtrip():
    cfg = ScenarioConfig()
    assert cfg.num_agents == 30 and cfg.arrival_rate == 0.6 and cfg.obs_radius == 400.0
    assert ScenarioConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.replace(num_agents=5).num_agents == 5


@pytest.mark.parametrize(
    "changes",
    [
        {"num_agents": 0},
        {"num_agents": -3},
        {"num_agents": 2.5},
        {"num_agents": True},
        {"arrival_rate": -0.1},
        {"arrival_rate": float("nan")},
        {"obs_radius": 0.0},
        {"obs_radius": -1.0},
        {"deadline_min": 50.0, "deadline_max": 40.0},
        {"deadline_min": 0.0},
        {"service_min": 90.0, "service_max": 80.0},
        {"horizon": 0},
        {"v_max": 0.0},
        {"a_max": -1.0},
        {"dt": 0.0},
        {"rate_profile": "sine"},
        {"max_obs_tasks": 0},
        {"ground_when_empty": 1},
    ],
)
def test_invalid_values_raise(changes):
    with pytest.raises(ValueError, match="invalid ScenarioConfig"):
        ScenarioConfig().replace(**changes)


def test_unknown_field_is_value_error():
    with pytest.raises(ValueError, match="unknown field"):
        ScenarioConfig.from_dict({"num_agent": 3})


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        ScenarioConfig().num_agents = 4  # type: ignore[misc]


def test_ramp_rate_has_mean_lambda():
    cfg = ScenarioConfig(arrival_rate=0.8)
    ts = [cfg.horizon * (i + 0.5) / 1000 for i in range(1000)]
    mean = sum(cfg.rate_at(t) for t in ts) / len(ts)
    assert mean == pytest.approx(0.8, rel=1e-6)
    assert cfg.rate_at(0) == pytest.approx(0.4) and cfg.rate_at(cfg.horizon) == pytest.approx(1.2)
