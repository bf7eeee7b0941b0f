"""The worlds: grid-world maps, their dynamics, and the gymnasium environments on them.

Imports nothing of the package outside :mod:`hel_torch.envs`: every other part may use the worlds.
"""

from pathlib import Path

from gymnasium.envs.registration import register, registry

from hel_torch.envs.gridmap import BUILTIN_MAPS, GridMap, MapError, load_map, parse_map
from hel_torch.envs.household import (
    HELD,
    NOT_HELD,
    PLACED,
    ExploreEnv,
    PickPlaceEnv,
    PickPlaceSimulator,
    pickplace_rule,
)
from hel_torch.envs.world import ACTION_NAMES, N_ACTIONS, World

ENV_IDS = {
    "hel_torch/HouseholdExplore-10x10-v0": ("ExploreEnv", "household_10x10"),
    "hel_torch/HouseholdExplore-20x20-v0": ("ExploreEnv", "household_20x20"),
    "hel_torch/HouseholdPickPlace-10x10-v0": ("PickPlaceEnv", "household_10x10"),
    "hel_torch/HouseholdPickPlace-20x20-v0": ("PickPlaceEnv", "household_20x20"),
    "hel_torch/FourRooms-v0": ("ExploreEnv", "fourrooms"),
    "hel_torch/DeadEnds-v0": ("ExploreEnv", "deadends"),
}


def world_name(env_id: str, map_file: str | None = None) -> str:
    """The name of the world an env runs on, for run directories, sweep domains and report titles: the map file's
    stem when one is given (the id's own map is then not used: a 5x5 room run as ``HouseholdExplore-10x10-v0``
    would be named after a world it never saw), else the id without its namespace."""
    if map_file is not None:
        return Path(map_file).stem
    return env_id.split("/")[-1]


def env_world(env_id: str, map_file: str | None = None, *, slip: float) -> World:
    """The world an env runs on, read as :func:`world_name` names it: the map file when one is given, else the id's
    own map. An id that is not a hel_torch world (and no map file) is a ``ValueError`` naming the ids there are."""
    if map_file is None and env_id not in ENV_IDS:
        raise ValueError(f"unknown env id {env_id!r} (one of {', '.join(ENV_IDS)})")
    return World.from_map(map_file or ENV_IDS[env_id][1], slip=slip)


for _env_id, (_cls, _map) in ENV_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=f"hel_torch.envs.household:{_cls}", kwargs={"map_file": _map})

__all__ = [
    "ACTION_NAMES",
    "BUILTIN_MAPS",
    "ENV_IDS",
    "ExploreEnv",
    "GridMap",
    "HELD",
    "MapError",
    "N_ACTIONS",
    "NOT_HELD",
    "PLACED",
    "PickPlaceEnv",
    "PickPlaceSimulator",
    "World",
    "env_world",
    "load_map",
    "parse_map",
    "pickplace_rule",
    "world_name",
]
