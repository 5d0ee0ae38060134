"""Node storage, the sibling-batch open list and per-cell pruning (planner.open_list)."""

from __future__ import annotations

import numpy as np
import pytest

from planner.open_list import Nodes, OpenList, one_per_cell


def test_pops_in_f_order_across_batches() -> None:
    ol = OpenList()
    ol.push_batch([1.0, 4.0, 6.0], 0)  # nodes 0, 1, 2
    ol.push_batch([2.0, 5.0], 3)  # nodes 3, 4
    ol.push_batch([3.0], 5)
    out = []
    while ol:
        out.append(ol.pop())
    assert out == [0, 3, 5, 1, 4, 2]


def test_ties_go_to_the_earlier_push() -> None:
    ol = OpenList()
    ol.push_batch([2.0, 2.0], 0)
    ol.push_batch([2.0], 2)
    ol.push_batch([1.0, 2.0], 3)
    # A sibling enters the heap when its predecessor is popped: node 4 (entered after popping 3)
    # comes before node 1 (entered after popping 0), both at f = 2.
    assert [ol.pop() for _ in range(5)] == [3, 0, 2, 4, 1]
    assert not ol
    with pytest.raises(IndexError):
        ol.pop()


def test_nodes_grow_and_keep_their_data() -> None:
    nodes = Nodes(n_wheels=4, cap=2)
    nodes.add_start(np.array([1.0, 2.0, 3.0]), np.full(4, np.nan), key=7, clear=0.5)
    for k in range(1, 6):
        nodes.reserve(1)
        nodes.pose[k] = [k, 0.0, 0.0]
        nodes.parent[k] = k - 1
        nodes.count += 1
    assert nodes.g.shape[0] >= 6 and nodes.count == 6
    np.testing.assert_array_equal(nodes.pose[0], [1.0, 2.0, 3.0])
    assert (int(nodes.key[0]), float(nodes.clear[0]), int(nodes.parent[0])) == (7, 0.5, -1)
    assert bool(nodes.verified[0]) and bool(nodes.floored[0]) and float(nodes.g[0]) == 0.0
    assert nodes.pose[:6, 0].tolist() == [1.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert nodes.lineage(5) == [1, 2, 3, 4, 5]
    assert nodes.lineage(0) == []


def test_one_per_cell_keeps_the_cheapest() -> None:
    keys = np.array([5, 3, 5, 3, 9])
    g = np.array([2.0, 1.0, 1.5, 0.5, 4.0])
    assert one_per_cell(keys, g, None).tolist() == [3, 2, 4]  # key order 3, 5, 9
    assert one_per_cell(np.array([1, 2, 3]), g[:3], None) is None  # nothing to drop
    assert one_per_cell(np.array([1]), g[:1], None) is None


def test_one_per_cell_prefers_the_siblings_not_likely_blocked() -> None:
    keys = np.array([5, 5, 5])
    g = np.array([1.0, 2.0, 3.0])
    blocked = np.array([True, False, False])
    assert one_per_cell(keys, g, blocked).tolist() == [1]
    assert one_per_cell(keys, g, np.array([True, True, True])).tolist() == [0]
