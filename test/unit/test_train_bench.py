"""stereonet_bench train: the trainer's own step timed per option, FLOPs counted, ratios printed."""

from __future__ import annotations

import argparse
import re

import pytest

from stereonet_ros.tools import bench
from stereonet_ros.tools.bench import train as train_bench


def test_options_parse_into_what_the_trainer_is_asked():
    option = train_bench.parse_option("threads2+batch4+channels-last+compile")
    assert (option.threads, option.batch, option.channels_last, option.compile) == (2, 4, True, True)
    assert train_bench.parse_option("threads1") == train_bench.StepOption(name="threads1")
    assert train_bench.parse_option("threads2+bf16").precision == "bf16"  # one option's autocast, not the run's
    assert train_bench.parse_option("threads2").precision is None
    for wrong in ("threads0", "batch", "fast"):
        with pytest.raises(argparse.ArgumentTypeError):
            train_bench.parse_option(wrong)


@pytest.mark.parametrize("options, message", [("threads1,fast", "unknown option part 'fast'"),
                                               (",", "--options: names nothing")])
def test_a_wrong_options_list_is_a_usage_error(options, message, capsys):
    with pytest.raises(SystemExit) as stop:
        bench.main(["train", "--options", options])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "usage: stereonet_bench train" in err and message in err


def test_table_has_a_row_per_option_and_flops_that_scale_with_the_batch(capsys):
    assert bench.main(["train", "--crop", "32x64", "--options", "threads1,threads1+batch2", "--warmup", "1",
                       "--steps", "2", "--precision", "fp32", "--k", "3", "--refinement-levels", "1"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| threads1")]
    assert len(rows) == 2 and "1.00x" in rows[0]
    flops = {int(batch): float(giga) for batch, giga in re.findall(r"batch (\d+): ([\d.]+) G", out)}
    assert set(flops) == {1, 2} and flops[2] == pytest.approx(2 * flops[1], rel=0.01) and flops[1] > 0


def test_the_adaptation_loop_times_the_adaptation_step_per_option(capsys):
    """--loop adaptation: a row per option for Adaptation.train_step (the online worker's step),
    its extra option parts parsed, the ratio to the first."""
    assert bench.main(["train", "--loop", "adaptation", "--options", "threads1,threads1+batch2+photometric",
                       "--crop", "32x128", "--k", "3", "--refinement-levels", "1", "--steps", "1", "--warmup", "0",
                       "--precision", "fp32"]) == 0
    table = capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith("| threads1")]
    assert len(rows) == 2 and rows[0].split("|")[4].strip() == "1.00x"
    assert "the adaptation's step on 8 generated scenes, crop 32x128" in table
    option = train_bench.parse_option("threads1+batch2+average-teacher")
    assert option.average_teacher and option.batch == 2 and not option.photometric
