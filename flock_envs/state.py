"""The batched swarm state and the per-step series that metrics read."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


class StateArrays(NamedTuple):
    """The arrays of a :class:`SwarmState` as one argument of the compiled kernels (by name)."""

    pos: np.ndarray  # (B, N, 2) float64, metres
    vel: np.ndarray  # (B, N, 2) float64, m/s
    alive: np.ndarray  # (B, N) bool
    arrived: np.ndarray  # (B, N) bool
    death_time: np.ndarray  # (B, N) float64, s
    arrival_time: np.ndarray  # (B, N) float64, s
    key: np.ndarray  # (B,) uint64: each episode's random key (flock_envs.realism)
    failed: np.ndarray  # (B, N) bool
    fail_index: np.ndarray  # (B, N) int64: the failed robots of each episode, first fail_count[b]
    fail_count: np.ndarray  # (B,) int64
    cmd: np.ndarray  # (B, N, 2) float64, m/s: commanded velocity
    gust: np.ndarray  # (B, 2) float64, m/s


class SeriesColumns(NamedTuple):
    """The arrays of a :class:`Series` as one argument of the compiled kernels (by name)."""

    gamma: np.ndarray  # (B, T+1) float64
    heading: np.ndarray  # (B, T+1) float64
    anisotropy: np.ndarray  # (B, T+1) float64
    n_active: np.ndarray  # (B, T+1) int64
    n_moving: np.ndarray  # (B, T+1) int64
    n_alive: np.ndarray  # (B, T+1) int64
    n_arrived: np.ndarray  # (B, T+1) int64


@dataclass
class SwarmState:
    """``B`` independent episodes of ``N`` robots, stepped in lock-step.

    A robot is *active* (in the flock: senses, is sensed, moves) while it is alive and
    has not arrived. Dead and arrived robots keep their last position and stop.
    """

    pos: np.ndarray  # (B, N, 2) float64, metres
    vel: np.ndarray  # (B, N, 2) float64, m/s
    alive: np.ndarray  # (B, N) bool
    arrived: np.ndarray  # (B, N) bool
    death_time: np.ndarray  # (B, N) float64, s; inf while alive
    arrival_time: np.ndarray  # (B, N) float64, s; inf until arrival
    steps: int = 0  # steps taken so far (shared by the batch)
    # The realism options' part of the state (flock_envs.realism); inert when every option is off.
    key: np.ndarray | None = None  # (B,) uint64: each episode's random key, from its own generator
    failed: np.ndarray | None = None  # (B, N) bool: dead by a hardware failure (failed => not alive)
    fail_index: np.ndarray | None = None  # (B, N) int64: the failed robots, in failure order ...
    fail_count: np.ndarray | None = None  # (B,) int64: ... the first fail_count[b] of row b
    cmd: np.ndarray | None = None  # (B, N, 2) float64, m/s: commanded velocity (relaxation_time)
    gust: np.ndarray | None = None  # (B, 2) float64, m/s: each episode's current wind gust

    def __post_init__(self) -> None:
        B, N = self.alive.shape
        if self.key is None:
            self.key = np.zeros(B, dtype=np.uint64)
        if self.failed is None:
            self.failed = np.zeros((B, N), dtype=bool)
        if self.fail_index is None:
            self.fail_index = np.zeros((B, N), dtype=np.int64)
        if self.fail_count is None:
            self.fail_count = np.zeros(B, dtype=np.int64)
        if self.cmd is None:
            self.cmd = self.vel.copy()
        if self.gust is None:
            self.gust = np.zeros((B, 2))

    @property
    def batch_size(self) -> int:
        return self.pos.shape[0]

    @property
    def n_agents(self) -> int:
        return self.pos.shape[1]

    @property
    def active(self) -> np.ndarray:  # (B, N) bool
        return self.alive & ~self.arrived

    @property
    def finished(self) -> np.ndarray:  # (B,) bool: every robot arrived or died
        return ~self.active.any(axis=1)

    def arrays(self) -> StateArrays:
        """The six arrays, for the kernels (the same arrays: the kernels update them in place)."""
        return StateArrays(self.pos, self.vel, self.alive, self.arrived, self.death_time, self.arrival_time,
                           self.key, self.failed, self.fail_index, self.fail_count, self.cmd, self.gust)

    def copy(self) -> "SwarmState":
        return SwarmState(self.pos.copy(), self.vel.copy(), self.alive.copy(), self.arrived.copy(),
                          self.death_time.copy(), self.arrival_time.copy(), self.steps, self.key.copy(),
                          self.failed.copy(), self.fail_index.copy(), self.fail_count.copy(), self.cmd.copy(),
                          self.gust.copy())

    @classmethod
    def initial(cls, pos: np.ndarray, vel: np.ndarray, key: np.ndarray | None = None) -> "SwarmState":
        """A fresh state from ``(B, N, 2)`` start positions and velocities (and ``(B,)`` episode keys)."""
        B, N, _ = pos.shape
        # copies: the simulator moves robots in place and must not touch the caller's arrays
        return cls(pos=np.array(pos, dtype=np.float64, order="C"),
                   vel=np.array(vel, dtype=np.float64, order="C"),
                   alive=np.ones((B, N), dtype=bool), arrived=np.zeros((B, N), dtype=bool),
                   death_time=np.full((B, N), np.inf), arrival_time=np.full((B, N), np.inf),
                   key=None if key is None else np.array(key, dtype=np.uint64).reshape(B))


@dataclass
class Series:
    """Per-step order-parameter series, column ``k`` = state after ``k`` steps.

    Written by the dynamics kernel; the metrics only read it (they never recompute
    physics). Columns past a batch member's end are left at their fill values. The
    arrays hold :attr:`capacity` columns, at least ``length``: the simulator starts
    with a few and grows them (:meth:`grow`) as an episode goes on, so memory follows
    the steps really taken, not the time limit.
    """

    gamma: np.ndarray  # (B, T+1) float64: mean distance of active robots to their centroid, m (eq. 4)
    heading: np.ndarray  # (B, T+1) float64: flock heading delta_t, rad (circular mean)
    anisotropy: np.ndarray  # (B, T+1) float64: mean squared wrapped heading deviation, rad^2
    n_active: np.ndarray  # (B, T+1) int64: robots in the flock
    n_moving: np.ndarray  # (B, T+1) int64: active robots with a heading (speed > heading_min_speed)
    n_alive: np.ndarray  # (B, T+1) int64
    n_arrived: np.ndarray  # (B, T+1) int64
    length: int = 0  # columns written so far

    @classmethod
    def empty(cls, batch_size: int, max_steps: int) -> "Series":
        shape = (batch_size, max_steps + 1)
        return cls(gamma=np.zeros(shape), heading=np.zeros(shape), anisotropy=np.zeros(shape),
                   n_active=np.zeros(shape, dtype=np.int64), n_moving=np.zeros(shape, dtype=np.int64),
                   n_alive=np.zeros(shape, dtype=np.int64), n_arrived=np.zeros(shape, dtype=np.int64))

    #: Bytes per column and batch member: four float64 and four int64 entries.
    BYTES_PER_COLUMN = 7 * 8

    @property
    def capacity(self) -> int:
        """Columns allocated (steps that fit: ``capacity - 1``)."""
        return self.gamma.shape[1]

    def grow(self, columns: int) -> None:
        """Enlarge every array to ``columns`` columns (in place; written columns kept, new ones zero)."""
        old = self.capacity
        if columns <= old:
            return
        for name in ("gamma", "heading", "anisotropy", "n_active", "n_moving", "n_alive", "n_arrived"):
            a = getattr(self, name)
            new = np.zeros((a.shape[0], columns), dtype=a.dtype)
            new[:, :old] = a
            setattr(self, name, new)

    def columns(self) -> SeriesColumns:
        """The seven arrays, named, for the kernels (a tuple: ``*columns()`` keeps this order)."""
        return SeriesColumns(self.gamma, self.heading, self.anisotropy, self.n_active, self.n_moving,
                self.n_alive, self.n_arrived)

    def view(self) -> "Series":
        """The written columns only, as contiguous copies (so row reductions do not depend on B)."""
        k = self.length
        c = np.ascontiguousarray
        return Series(c(self.gamma[:, :k]), c(self.heading[:, :k]), c(self.anisotropy[:, :k]),
                      c(self.n_active[:, :k]), c(self.n_moving[:, :k]), c(self.n_alive[:, :k]),
                      c(self.n_arrived[:, :k]), k)
