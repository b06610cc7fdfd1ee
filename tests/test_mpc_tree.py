"""Scenario tree: counts, branches and non-anticipativity groups (paper eq. non-ant)."""

import itertools

import numpy as np
import pytest

from torchship.mpc.tree import Branch, ScenarioTree


def test_paper_figure_example():
    tree = ScenarioTree(3, robust_horizon=2, horizon=4)
    assert tree.num_scenarios == 9
    assert tree.input_groups(0) == [list(range(9))]
    assert tree.input_groups(1) == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    for i in (2, 3):
        assert tree.input_groups(i) == [[k] for k in range(9)]


def test_paper_setting():
    tree = ScenarioTree(3, robust_horizon=1, horizon=20)
    assert tree.num_scenarios == 3
    assert tree.num_nodes == 1 + 3 * 19
    assert tree.input_groups(0) == [[0, 1, 2]]
    assert tree.input_groups(1) == [[0], [1], [2]]
    # scenario k realises branch k at every stage: nominal, f2 dead, f3 dead
    assert (tree.branch_index == np.arange(3)[:, None]).all()
    assert [b.failed for b in tree.branches] == [None, 2, 3]


@pytest.mark.parametrize("m_d,n_r,n", [(1, 0, 3), (2, 1, 5), (2, 3, 4), (3, 2, 6), (3, 3, 3)])
def test_groups_are_shared_histories(m_d, n_r, n):
    tree = ScenarioTree(m_d, n_r, n)
    assert tree.num_scenarios == m_d**n_r
    for i in range(n):
        groups = tree.input_groups(i)
        assert sorted(itertools.chain(*groups)) == list(range(tree.num_scenarios))
        for g in groups:
            for k, l in itertools.combinations(range(tree.num_scenarios), 2):
                same_history = (tree.branch_index[k, :i] == tree.branch_index[l, :i]).all()
                assert same_history == (k in g and l in g) or not (k in g or l in g)
                if k in g and l in g:
                    assert tree.node_index[k, i] == tree.node_index[l, i]
        # the uncertainty is held after the robust horizon
        if i >= max(n_r, 1):
            assert (tree.branch_index[:, i] == tree.branch_index[:, max(n_r, 1) - 1]).all()
    # distinct nodes per stage equal the number of groups
    assert tree.num_nodes == sum(len(tree.input_groups(i)) for i in range(n))


def test_bad_input():
    with pytest.raises(ValueError, match="horizon"):
        ScenarioTree(3, 1, 0)
    with pytest.raises(ValueError, match="robust_horizon"):
        ScenarioTree(3, 5, 4)
    with pytest.raises(ValueError, match="branches"):
        ScenarioTree(7, 1, 4)
    with pytest.raises(ValueError, match="failed"):
        Branch("x", failed=4)
    with pytest.raises(ValueError, match="stage"):
        ScenarioTree(3, 1, 4).input_groups(4)


def test_row_layout_of_the_paper_tree():
    """State rows k(N+1) + i, dynamics rows kN + i from x_{k,i} to x_{k,i+1}, their input
    nodes the tree's: by hand for M = 3, N = 4."""
    from torchship.mpc.tree import ScenarioTree

    tree = ScenarioTree(3, robust_horizon=1, horizon=4)
    rows = tree.row_layout()
    assert rows.first.tolist() == [0, 5, 10] and rows.terminal.tolist() == [4, 9, 14]
    assert rows.prev.tolist() == [0, 1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13]
    assert (rows.next == rows.prev + 1).all()
    assert rows.scen_of_row.tolist() == [0] * 5 + [1] * 5 + [2] * 5
    assert rows.stage_of_step.tolist() == [0, 1, 2, 3] * 3
    assert rows.node_of_step[[0, 4, 8]].tolist() == [0, 0, 0]  # the shared first input
    assert rows.node_of_step.tolist() == tree.node_index.reshape(-1).tolist()
