"""Training recipes as TOML files (``configs/<recipe>.toml``): read, validate, override.

A file holds what a :class:`~stagrl.experiments.train.Recipe` holds, one table per
component config, each key a field of that config class::

    algo = "stagrl"
    description = "..."
    [scenario]   # ScenarioConfig fields
    [ppo]        # PPOConfig fields
    [actor]      # ActorConfig fields
    [critic]     # CriticConfig fields

``stagrl train --config FILE`` runs it as ``--recipe NAME`` runs the recipe of that name
(the shipped files build the same settings: tests/test_config_files.py); ``--set
SECTION.KEY=VALUE`` overrides one field of a section. Unknown tables and keys, and values
a config refuses, are a one-line ``ValueError`` naming the file.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from stagrl.config import ScenarioConfig
from stagrl.experiments.train import Recipe

SECTIONS = ("scenario", "ppo", "actor", "critic")
_TOP = ("algo", "description", *SECTIONS)
# the algorithms whose recipes these are (``--recipe`` is stagrl's); both train on PPOConfig
ALGOS = ("stagrl", "stagrl-auction")


def section_classes(algo: str = "stagrl") -> dict[str, type]:
    """The config class of each section for ``algo``."""
    from stagrl.algorithms import PPOConfig, get_algorithm

    spec = get_algorithm(algo)
    return {
        "scenario": ScenarioConfig,
        "ppo": PPOConfig,
        "actor": spec.actor_config,
        "critic": spec.critic_config,
    }


def check_recipe(recipe: Recipe, algo: str = "stagrl", where: str = "recipe") -> None:
    """``ValueError`` unless every section's keys are fields of its config class and the
    configs accept the values (each built on its defaults, as training builds it)."""
    classes = section_classes(algo)
    for section in SECTIONS:
        cls = classes[section]
        changes = getattr(recipe, section)
        known = cls.field_names()
        unknown = sorted(set(changes) - set(known))
        if unknown:
            raise ValueError(
                f"{where}: [{section}] has no field {unknown[0]!r} ({cls.__name__}; known: "
                f"{', '.join(known)})"
            )
        try:
            cls().replace(**changes)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: [{section}]: {exc}") from None


def load_config(path: Path | str) -> tuple[str, Recipe]:
    """``(algo, recipe)`` from a recipe file (``ValueError`` on any bad content)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--config {path}: no such file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"--config {path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - set(_TOP))
    if unknown:
        raise ValueError(f"--config {path}: unknown key {unknown[0]!r}; known: {', '.join(_TOP)}")
    algo = data.get("algo", "stagrl")
    if algo not in ALGOS:
        raise ValueError(f"--config {path}: algo must be one of {', '.join(ALGOS)}, got {algo!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ValueError(f"--config {path}: description must be a string")
    sections: dict[str, dict[str, Any]] = {}
    for section in SECTIONS:
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ValueError(f"--config {path}: {section} must be a table ([{section}])")
        sections[section] = dict(table)
    recipe = Recipe(description, **sections)
    check_recipe(recipe, algo, f"--config {path}")
    return algo, recipe


def override(recipe: Recipe, changes: dict[str, Any], algo: str = "stagrl") -> Recipe:
    """``recipe`` with ``{"section.key": value}`` changes applied (``ValueError`` on an
    unknown section or field)."""
    sections = {s: dict(getattr(recipe, s)) for s in SECTIONS}
    for dotted, value in changes.items():
        section, _, key = dotted.partition(".")
        if section not in SECTIONS or not key:
            raise ValueError(
                f"--set {dotted}: expected SECTION.KEY with SECTION one of {', '.join(SECTIONS)}"
            )
        sections[section][key] = value
    out = Recipe(recipe.description, **sections)
    check_recipe(out, algo, "--set")
    return out


__all__ = ["SECTIONS", "check_recipe", "load_config", "override", "section_classes"]
