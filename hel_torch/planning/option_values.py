"""The value of the Pickup-and-Place task when options are the choices, by SMDP value iteration
over option models.

An option's model gives, from each state s where it may start, its discounted duration
S^o(s) = Σ_{t<k} γ^t  (the row sum of U^o φ(s), Eq. 19: with one-hot features U^o φ(s) is the
discounted occupancy, so the option's return for a reward vector r is U^o r, the point of universal
option models) and its discounted termination distribution P^o φ(s) (Eq. 20). For a task with a
reward r_step on every primitive step and a bonus on the step that arrives at a cell, the option's
Bellman equation (Sutton, Precup & Singh 1999, Eq. 4) reads

    Q(s, o) = r_step S^o(s) + Σ_{s'} P^o(s, s') (bonus(s') / γ + V(s'))

(the bonus falls on the option's last step, k − 1, so it is discounted by γ^{k−1} = γ^k / γ), and
V(s) = max_o Q(s, o), with a primitive step (true dynamics) wherever no option may start. Two users:

* :func:`hel_torch.experiments.option_check.option_chain_value`: the options' *exact* models at
  γ = 1, the best any chain of them can do (``benchmarks/option_chain_value.py``);
* the option-based MCTS with ``mcts.rollout=option_models``: the options' *learned* models at the
  planner's γ value its leaves (:class:`hel_torch.planning.mcts.MCTS`).

A pickup (or a placing) counts only where an option ends: an execution that passes over the
object's cell without ending there picks it up in the world, not in this value.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from hel_torch.envs.world import World
from hel_torch.skills.options import Option


@dataclass
class OptionModel:
    """One option as a choice of the task's value iteration.

    ``starts`` are the global cells where it is a choice, ``duration[i]`` its discounted expected
    duration from ``starts[i]`` (S^o above), ``ends[i, j]`` its discounted probability of ending at
    global cell ``cells[j]``."""

    starts: np.ndarray
    duration: np.ndarray
    ends: np.ndarray
    cells: np.ndarray


def learned_option_models(options: Iterable[Option]) -> list[OptionModel]:
    """The learned U^o and P^o of every learned option, at every cell where it may start."""
    models = []
    for option in options:
        if not option.learned:
            continue
        u, p = option.model_rows()
        starts = option.cells[option.startable]
        local = option.local[starts]
        models.append(OptionModel(starts, u[local].sum(1), p[local], option.cells))
    return models


def task_values(
    world: World,
    models: list[OptionModel],
    object_cell: int,
    destination: int,
    rewards: tuple[float, float, float],
    gamma: float,
    tolerance: float = 1e-9,
    max_sweeps: int = 100_000,
) -> np.ndarray:
    """V[held, cell] of the Pickup-and-Place task with the options of ``models`` as the choices
    (primitives only where none may start), by value iteration until no value changes by more than
    ``tolerance``. ``rewards`` = (every step, pickup bonus, placing bonus), as the env's rule."""
    step, pickup, place = rewards
    n = world.n_cells
    next_cells, probs = world.true_transitions()
    option_free = np.ones(n, dtype=bool)
    for model in models:
        option_free[model.starts] = False
    values = np.zeros((2, n))

    def arrive(held: int, cells: np.ndarray) -> np.ndarray:
        """bonus / γ + V after arriving at ``cells`` (placing ends the task: V = 0 after it)."""
        if held:
            return np.where(cells == destination, place / gamma, values[1, cells])
        return np.where(cells == object_cell, pickup / gamma + values[1, cells], values[0, cells])

    for _ in range(max_sweeps):
        new = np.full((2, n), -np.inf)
        for held in (0, 1):
            for model in models:
                value = step * model.duration + model.ends @ arrive(held, model.cells)
                new[held, model.starts] = np.maximum(new[held, model.starts], value)
            primitive = (step + gamma * (probs * arrive(held, next_cells)).sum(-1)).max(1)
            new[held, option_free] = primitive[option_free]
        new[1, destination] = 0.0
        change = np.abs(new - values).max()
        values = new
        if change < tolerance:
            break
    return values
