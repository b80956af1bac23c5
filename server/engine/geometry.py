"""The map relative to each goal: path distance in cells and the robot's mode.

Features of the learned model (``FeatureTables``), simulated users and the oracles read
these tables; they are per map, computed once per :class:`World` (cached) and indexed by
goal first, like the value tables: ``dist[g, s]``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import shortest_path

from .world import World

__all__ = ["DIST_BINS", "dist_bin", "path_distance", "robot_mode"]

#: lower edges of the path-distance bins features test (cells to the goal): bin i holds
#: distances in ``[DIST_BINS[i], DIST_BINS[i + 1])``, the last bin everything from its edge
#: on (and cells that cannot reach the goal)
DIST_BINS: tuple[int, ...] = (0, 3, 6, 10, 16)


@lru_cache(maxsize=16)
def path_distance(world: World) -> NDArray[np.float64]:
    """``dist[g, s]``: the fewest cell moves from s's cell to goal g's cell, ignoring the
    mode, slow cells and rotations (``inf`` where the goal cannot be reached, 0 on it).
    Both modes of a cell share the value."""
    h, w = world.height, world.width
    free = world.valid[::2]  # per cell
    idx = np.arange(h * w).reshape(h, w)
    rows, cols = [], []
    for a, b in ((idx[:, :-1], idx[:, 1:]), (idx[:-1, :], idx[1:, :])):
        a, b = a.reshape(-1), b.reshape(-1)
        ok = free[a] & free[b]
        rows += [a[ok], b[ok]]
        cols += [b[ok], a[ok]]
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = sp.csr_array((np.ones(r.size), (r, c)), shape=(h * w, h * w))
    goal_cells = [gy * w + gx for gx, gy in world.map.goals]
    d = shortest_path(graph, directed=False, unweighted=True, indices=goal_cells)
    out = np.repeat(np.asarray(d, dtype=np.float64), 2, axis=1)  # (G, S): both modes
    out.flags.writeable = False
    return out


def dist_bin(dist: NDArray[np.float64]) -> NDArray[np.int8]:
    """The :data:`DIST_BINS` bin of each distance (unreachable: the last bin)."""
    d = np.where(np.isfinite(dist), dist, np.inf)
    out: NDArray[np.int8] = (np.searchsorted(np.asarray(DIST_BINS), d, side="right") - 1).astype(
        np.int8
    )
    return out


def robot_mode(world: World) -> NDArray[np.int8]:
    """``mode[s]``: 0 (H) or 1 (V)."""
    out: NDArray[np.int8] = (np.arange(world.n_states) % 2).astype(np.int8)
    return out
