"""The worlds: grid-world maps, their dynamics, and the gymnasium environments on them."""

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
    "load_map",
    "parse_map",
    "pickplace_rule",
]
