"""`stereonet_bench node` and `stereonet_bench replay` measure what the node serves by default:
their options default to the node's parameter table (guide, k, refinement_levels, precision,
input_scale), not to values of their own."""

from __future__ import annotations

import pytest

from stereonet_ros.pipeline.parameters import SPECS
from stereonet_ros.tools.bench import node as node_bench
from stereonet_ros.tools.bench import replay as replay_bench


@pytest.mark.parametrize("bench", [node_bench, replay_bench], ids=["node", "replay"])
def test_a_bare_bench_runs_with_the_nodes_defaults(bench):
    args = bench.build_parser().parse_args([])
    assert args.guide == SPECS["guide"].default == "sgbm"  # the node serves the guided frame
    assert (args.k, args.refinement_levels, args.precision) == \
        (SPECS["k"].default, SPECS["refinement_levels"].default, SPECS["precision"].default)
    assert not args.no_compile and SPECS["compile"].default


def test_the_node_bench_starts_its_node_at_the_nodes_input_scale():
    args = node_bench.build_parser().parse_args([])
    assert float(args.input_scales.split(",")[0]) == SPECS["input_scale"].default


@pytest.mark.parametrize("bench", [node_bench, replay_bench], ids=["node", "replay"])
def test_the_guide_can_still_be_turned_off(bench):
    assert bench.build_parser().parse_args(["--guide", "none"]).guide == "none"
