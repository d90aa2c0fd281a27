"""The suite's own scheduling (tests/conftest.py): the longest tests are dealt to the xdist workers' blocks."""

from conftest import spread_longest_first


def test_longest_tests_start_the_worker_blocks_by_the_lpt_rule():
    ids = ["m::a", "m::b", "m::L1[x]", "m::L1[y]", "n::c", "n::L2", "n::d", "o::L3", "o::e", "o::f", "o::g"]
    cost = {"m::L1": 10, "n::L2": 9, "o::L3": 5}
    order = spread_longest_first(ids, cost, workers=2)
    named = [ids[j] for j in order]
    # By hand: worksteal's blocks hold 11 // 2 = 5 tests, then 6. Dealt longest first to the least-loaded
    # block (ties: the first): L1[x] -> 0 (load 10), L1[y] -> 1 (10), L2 -> 0 (19), L3 -> 1 (15); the other
    # tests fill block 0 to 5 and block 1 to 6 in collection order.
    assert named[:5] == ["m::L1[x]", "n::L2", "m::a", "m::b", "n::c"]
    assert named[5:] == ["m::L1[y]", "o::L3", "n::d", "o::e", "o::f", "o::g"]
    assert sorted(order) == list(range(len(ids)))


def test_one_worker_runs_the_longest_first_and_nothing_is_lost():
    ids = [f"t::x{i}" for i in range(6)] + ["t::long", "t::longer"]
    order = spread_longest_first(ids, {"t::long": 1.0, "t::longer": 2.0}, workers=1)
    assert [ids[j] for j in order] == ["t::longer", "t::long"] + ids[:6]
    # more long tests than a block holds: the full block takes no more
    order = spread_longest_first(["a", "b", "c"], {"a": 3, "b": 2, "c": 1}, workers=3)
    assert [["a", "b", "c"][j] for j in order] == ["a", "b", "c"]
    assert spread_longest_first([], {"a": 1}, workers=2) == []
