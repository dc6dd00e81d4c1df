"""Hydra search-path plugin: BenchMARL's own command finds the ``stagrl/swarm`` task.

Hydra imports every module of the ``hydra_plugins`` namespace package when an app starts
and asks each :class:`SearchPathPlugin` for config folders. In a BenchMARL app (``python -m
benchmarl.run task=stagrl/swarm algorithm=mappo``) this one registers the task in
BenchMARL's registries (:func:`stagrl.experiments.benchmarl.register`) and adds the folder
holding ``task/stagrl/swarm.yaml``; in any other hydra app it does nothing.
"""

from __future__ import annotations

import sys

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class StagrlSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if "benchmarl" not in sys.modules:  # not a BenchMARL app
            return
        from stagrl.experiments.benchmarl import HYDRA_CONF, register

        register()
        search_path.append(provider="stagrl", path=f"file://{HYDRA_CONF}")
