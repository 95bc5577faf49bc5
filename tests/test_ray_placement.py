"""The Ray launcher's placement rules and its one-line report of what the cluster lacks
(`workers.launch.ray_placement`), on ``ray.nodes()``-shaped dicts: no Ray needed. The real
clusters are in tests/test_ray_launcher.py (slow)."""
from __future__ import annotations

import pytest
from click.testing import CliRunner
from hypothesis import given
from hypothesis import strategies as st

from workers.launch.ray_placement import (DEFAULT_SERVER_CPUS, DEFAULT_WORKER_CPUS,
                                          LABEL_SHARE, ActorNeed, add_up, check_cpus,
                                          choose_a3c_node, cluster_has, early_shortfall,
                                          fmt_resources, run_needs, short_of, unplaced_report)
from workers.launch.supervisor import actors_note, progress_line


def node(node_id: str, cpus: float, alive: bool = True, **custom: float) -> dict:
    return {"NodeID": node_id, "Alive": alive, "NodeManagerAddress": "127.0.0.1",
            "NodeManagerPort": 7000, "Resources": {"CPU": cpus, "memory": 1e10,
                                                   "object_store_memory": 1e8,
                                                   "node:127.0.0.1": 1.0, **custom}}


def test_the_readme_sized_run_fits_on_two_cpus_with_the_defaults():
    needs = run_needs(2, 1, DEFAULT_SERVER_CPUS, DEFAULT_WORKER_CPUS, None)
    assert [a.name for a in needs] == ["server", "a3c-0", "a3c-1", "demo-0"]
    assert add_up(a.resources for a in needs) == {"CPU": 2.0}
    assert early_shortfall(needs, [node("a", 2)]) is None


def test_the_issue_run_with_one_cpu_per_actor_is_short_and_the_line_says_of_what():
    needs = run_needs(1, 1, 1.0, 1.0, None)
    assert early_shortfall(needs, [node("a", 2)]) == (
        "the run needs 3 CPU but the cluster has 2 CPU: short of 1 CPU")
    line = unplaced_report([needs[2]], needs, [node("a", 2)], 30.0, None)
    assert line == ("not placed after 30 s: demo-0 (1 CPU); the run needs 3 CPU, the cluster "
                    "(1 live node) has 2 CPU: short of 1 CPU")
    assert "\n" not in line


def test_a_missing_label_is_reported_with_the_amount_the_run_needs():
    needs = run_needs(1, 2, 0.5, 0.5, "planner")
    assert needs[-1].resources == {"CPU": 0.5, "planner": LABEL_SHARE}
    nodes = [node("a", 4), node("b", 2, alive=False, planner=8)]  # the labelled node is dead
    line = unplaced_report(needs[2:], needs, nodes, 12.4, "planner")
    assert line == ("not placed after 12 s: demo-0 (0.5 CPU, 0.001 planner), demo-1 (0.5 CPU, "
                    "0.001 planner); the run needs 2 CPU, 0.002 planner, the cluster (1 live "
                    "node) has 4 CPU, 0 planner: short of 0.002 planner")


def test_enough_in_all_but_not_where_allowed_names_the_rule_and_what_is_free():
    needs = run_needs(3, 1, 0.5, 1.0, "planner")
    nodes = [node("a", 2), node("b", 8, planner=1)]  # A3C workers may not use b's CPUs
    line = unplaced_report([needs[3]], needs, nodes, 30.0, "planner",
                           free_now={"CPU": 6.5, "planner": 0.999})
    assert line.endswith("enough in all, but not where these actors may go (a3c: nodes "
                         "without 'planner') or held by other jobs (free now: 6.5 CPU, "
                         "0.999 planner)")


def test_a3c_workers_go_to_the_unlabelled_node_with_the_most_cpus_left():
    nodes = [node("b", 4), node("a", 4), node("p", 16, planner=2), node("z", 64, alive=False)]
    assert choose_a3c_node(nodes, "planner", {}) == "a"  # a tie: the lower id
    assert choose_a3c_node(nodes, "planner", {"a": 0.5}) == "b"
    assert choose_a3c_node(nodes, "planner", {"a": 1, "b": 3.5}) == "a"
    assert choose_a3c_node([node("p", 16, planner=2)], "planner", {}) is None


@pytest.mark.parametrize("value, zero_ok, ok", [
    (0.5, False, True), (1.0, False, True), (2.0, False, True), (0.0, True, True),
    (0.0, False, False), (1.5, False, False), (-0.1, True, False), (float("nan"), True, False)])
def test_cpu_shares_follow_rays_rule(value, zero_ok, ok):
    if ok:
        assert check_cpus(value, "--worker-cpus", zero_ok) == value
    else:
        with pytest.raises(ValueError, match="--worker-cpus"):
            check_cpus(value, "--worker-cpus", zero_ok)


@given(st.dictionaries(st.sampled_from(["CPU", "planner", "gpu"]),
                       st.floats(0, 100, allow_nan=False), max_size=3),
       st.dictionaries(st.sampled_from(["CPU", "planner", "gpu"]),
                       st.floats(0, 100, allow_nan=False), max_size=3))
def test_what_is_short_plus_what_is_there_covers_the_need(need, have):
    lack = short_of(need, have)
    for key, amount in need.items():
        assert have.get(key, 0.0) + lack.get(key, 0.0) >= amount - 1e-6
        assert (key in lack) == (amount - have.get(key, 0.0) > 1e-9)


def test_cluster_totals_leave_out_dead_nodes_and_rays_own_markers():
    assert cluster_has([node("a", 2), node("b", 3, planner=2), node("c", 8, alive=False)]) == {
        "CPU": 5.0, "planner": 2.0}
    assert fmt_resources({"planner": 0.001, "CPU": 2.5}) == "2.5 CPU, 0.001 planner"
    assert fmt_resources({}) == "nothing"


def test_progress_lines_count_live_pending_and_lost_actors():
    snap = {"version": 3, "roles": {"demonstrator": {"accepted": 7}}}
    line = progress_line(snap, 12.0, {"live": ["a3c-0", "a3c-1"], "pending": ["demo-0"],
                                      "lost": []})
    assert line.endswith("demo updates 7 frames 0 episodes 0  actors live 2 pending 1 "
                         "(demo-0) lost 0")
    assert "actors" not in progress_line(snap, 12.0)  # the local launcher's lines as before
    assert actors_note({"live": [], "pending": [], "lost": ["demo-0", "demo-1"]}) == (
        "actors live 0 pending 0 lost 2 (demo-0, demo-1)")


def test_the_ray_options_are_refused_with_the_local_launcher_and_bad_shares_say_why():
    from cli import main

    runner = CliRunner()
    res = runner.invoke(main, ["train", "--server-cpus", "1", "--allow-partial"])
    assert res.exit_code == 2 and "--server-cpus, --allow-partial need --launcher ray" in \
        res.output
    res = runner.invoke(main, ["train", "--launcher", "ray", "--worker-cpus", "1.5",
                               "--workers", "1", "--demonstrators", "0"])
    assert res.exit_code == 1, res.output
    assert "--worker-cpus must be a fraction below 1 or a whole number" in res.output
    res = runner.invoke(main, ["train", "--launcher", "ray", "--worker-cpus", "0"])
    assert res.exit_code == 2 and "--worker-cpus" in res.output


def test_actor_need_defaults_to_no_resources():
    assert ActorNeed("server", "server").resources == {}
    assert run_needs(0, 1, 0.0, 1.0, None)[0].resources == {}


def test_a_cluster_address_where_nothing_listens_is_refused_at_once_in_one_line():
    import socket
    import time

    from workers.launch.ray_launcher import check_reachable

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=rf"nothing answers at the Ray address 127\.0\.0\.1:"
                                           rf"{port} \(.*\): is its head started"):
        check_reachable(f"127.0.0.1:{port}", timeout_s=5.0)
    assert time.monotonic() - t0 < 5.0
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        check_reachable(f"127.0.0.1:{s.getsockname()[1]}", timeout_s=5.0)
    check_reachable("auto")  # Ray's to resolve
