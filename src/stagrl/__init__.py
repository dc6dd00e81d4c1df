"""stagrl: STA-GRL and baselines for multi-agent dynamic task allocation."""

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv

__version__ = "0.1.0"

__all__ = ["ScenarioConfig", "SwarmEnv", "__version__"]
