"""A bounded replay buffer of transitions (s, a, s') as cell indices, sampled uniformly.

Storage is preallocated, so memory is fixed by ``capacity`` however long a run is; once full,
the oldest transition is overwritten. Sampling uses the buffer's own generator, whose state is
part of :meth:`state_dict` so that a resumed run draws the same minibatches. :class:`ReplayTable`
keeps the buffers of a population's runs in one array, written and sampled for all of them at once
(each buffer still draws with its own generator).
"""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    def __init__(self, capacity: int, seed: int, storage: np.ndarray | None = None):
        """``storage``: the ``[3, capacity]`` int64 array to keep (cells, actions, next cells) in (a
        view, shared: a member's row of a :class:`ReplayTable`); zeros of its own otherwise."""
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        storage = np.zeros((3, capacity), dtype=np.int64) if storage is None else storage
        if storage.shape != (3, capacity):
            raise ValueError(f"replay storage must be [3, {capacity}], got {list(storage.shape)}")
        self.cells, self.actions, self.next_cells = storage
        self.size = 0
        self.cursor = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, cell: int, action: int, next_cell: int) -> None:
        i = self.cursor
        self.cells[i], self.actions[i], self.next_cells[i] = cell, action, next_cell
        self._advance()

    def _advance(self) -> None:
        """Count the transition just written at ``cursor`` (by :meth:`add` or :meth:`ReplayTable.add`)."""
        self.cursor = (self.cursor + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A uniform minibatch (with replacement) of (cells, actions, next_cells) tensors."""
        return self._at(self._draw(batch_size))

    def _with_newest(self, batch_size: int) -> np.ndarray:
        """The slots of a minibatch with the transition added last in front (the current experience a
        learner sees together with ``batch_size − 1`` replayed ones, :meth:`ReplayTable.sample_with_newest`)."""
        newest = (self.cursor - 1) % self.capacity
        return np.concatenate([[newest], self._draw(batch_size - 1)])

    def _draw(self, batch_size: int) -> np.ndarray:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self.rng.integers(0, self.size, size=batch_size)

    def _at(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return (
            torch.from_numpy(self.cells[index]),
            torch.from_numpy(self.actions[index]),
            torch.from_numpy(self.next_cells[index]),
        )

    def transitions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every stored transition: (cells, actions, next_cells) arrays, in no particular order."""
        n = self.size
        return self.cells[:n], self.actions[:n], self.next_cells[:n]

    def states(self) -> torch.Tensor:
        """The distinct cells the buffer mentions, as states or next states (sorted)."""
        n = self.size
        return torch.from_numpy(np.unique(np.concatenate([self.cells[:n], self.next_cells[:n]])))

    def state_dict(self) -> dict:
        n = self.size
        return {
            "capacity": self.capacity,
            "cells": self.cells[:n].copy(),
            "actions": self.actions[:n].copy(),
            "next_cells": self.next_cells[:n].copy(),
            "cursor": self.cursor,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"checkpoint replay capacity {state['capacity']} != configured {self.capacity}")
        n = len(state["cells"])
        self.cells[:n], self.actions[:n], self.next_cells[:n] = state["cells"], state["actions"], state["next_cells"]
        self.size, self.cursor = n, state["cursor"]
        self.rng.bit_generator.state = state["rng"]


class ReplayTable:
    """The replay buffers of B runs (one seed each) in one ``[B, 3, capacity]`` array: :meth:`add`
    and :meth:`sample_with_newest` serve every run at once; :meth:`member` is run b's own buffer, a
    view of its row."""

    def __init__(self, capacity: int, seeds: list[int]):
        self.storage = np.zeros((len(seeds), 3, capacity), dtype=np.int64)
        self.buffers = [ReplayBuffer(capacity, seed, storage=row) for seed, row in zip(seeds, self.storage)]
        self._rows = np.arange(len(seeds))

    def member(self, b: int) -> ReplayBuffer:
        return self.buffers[b]

    def add(self, cells: np.ndarray, actions: np.ndarray, next_cells: np.ndarray) -> None:
        """Run b's transition (cells[b], actions[b], next_cells[b]) into its buffer, for every run."""
        self.storage[self._rows, :, [buffer.cursor for buffer in self.buffers]] = np.stack(
            [cells, actions, next_cells], 1
        )
        for buffer in self.buffers:
            buffer._advance()

    def sample_with_newest(self, batch_size: int) -> np.ndarray:
        """Each run's newest transition and ``batch_size − 1`` replayed ones, drawn by its own
        generator: ``[3, B, batch_size]`` (cells, actions, next cells; run b's in row b)."""
        slots = np.stack([buffer._with_newest(batch_size) for buffer in self.buffers])  # [B, batch]
        return self.storage[self._rows[:, None, None], np.arange(3)[:, None], slots[:, None, :]].transpose(1, 0, 2)
