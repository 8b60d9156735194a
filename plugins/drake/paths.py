"""Collision-free joint-space paths: a checked straight line, else RRT-Connect and shortcuts.

``valid_edge(qa, qb)`` is the whole world model (Drake's collision checker at its edge
step, plus whatever else the caller demands, such as the workspace); this module only
searches. RRT-Connect after Kuffner and LaValle (2000): two trees grown towards random
samples and towards each other; the path found is then shortened by random shortcuts.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Edge = Callable[[np.ndarray, np.ndarray], bool]


def connect(
    qa: np.ndarray,
    qb: np.ndarray,
    valid_edge: Edge,
    lower: np.ndarray,
    upper: np.ndarray,
    rng: np.random.Generator,
    max_iterations: int = 1500,
    step: float = 0.25,
) -> list[np.ndarray] | None:
    """Waypoints from qa to qb along valid edges, or None when none is found."""
    if valid_edge(qa, qb):
        return [qa, qb]
    path = rrt_connect(qa, qb, valid_edge, lower, upper, rng, max_iterations, step)
    return None if path is None else shortcut(path, valid_edge, rng)


def rrt_connect(qa, qb, valid_edge: Edge, lower, upper, rng, max_iterations: int, step: float):
    # Sample near the two ends' span (plus a margin) rather than the whole joint range:
    # the sixth axis alone spans 800 degrees and would dilute the search.
    lo = np.maximum(lower, np.minimum(qa, qb) - 1.5)
    hi = np.minimum(upper, np.maximum(qa, qb) + 1.5)
    trees = ([qa], [None]), ([qb], [None])  # (nodes, parent index)
    for _ in range(max_iterations):
        sample = rng.uniform(lo, hi)
        grow, other = trees
        new = _extend(grow, sample, valid_edge, step)
        if new is not None:
            reached = _extend_until(other, grow[0][new], valid_edge, step)
            if reached is not None:
                a, b = _branch(grow, new), _branch(other, reached)
                path = a[::-1] + b
                return path if np.allclose(path[0], qa) else path[::-1]
        trees = (trees[1], trees[0])
    return None


def _extend(tree, target, valid_edge: Edge, step: float) -> int | None:
    nodes, parents = tree
    near = int(np.argmin([np.linalg.norm(n - target) for n in nodes]))
    direction = target - nodes[near]
    dist = np.linalg.norm(direction)
    new = target if dist <= step else nodes[near] + direction * (step / dist)
    if not valid_edge(nodes[near], new):
        return None
    nodes.append(new)
    parents.append(near)
    return len(nodes) - 1


def _extend_until(tree, target, valid_edge: Edge, step: float) -> int | None:
    while True:
        index = _extend(tree, target, valid_edge, step)
        if index is None:
            return None
        if np.linalg.norm(tree[0][index] - target) < 1e-9:
            return index


def _branch(tree, index: int) -> list[np.ndarray]:
    nodes, parents = tree
    out = []
    while index is not None:
        out.append(nodes[index])
        index = parents[index]
    return out


def shortcut(path: list[np.ndarray], valid_edge: Edge, rng: np.random.Generator, tries: int = 60):
    """Drop waypoints between two whose straight edge is valid."""
    path = list(path)
    for _ in range(tries):
        if len(path) <= 2:
            break
        i, j = sorted(rng.choice(len(path), size=2, replace=False))
        if j - i > 1 and valid_edge(path[i], path[j]):
            path = path[: i + 1] + path[j:]
    return path
