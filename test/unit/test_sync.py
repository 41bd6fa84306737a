import pytest

from stereonet_ros.pipeline.sync import SequenceGaps, StampGaps, StereoSynchronizer

S = 1_000_000_000


def test_exact_pairs_equal_stamps_only():
    sync = StereoSynchronizer()
    sync.add_info("left", 0, "li")
    sync.add_info("right", 0, "ri")
    assert sync.add_image("left", 1 * S, "l1") is None
    assert sync.add_image("right", 1 * S + 1, "r1") is None  # 1 ns off: not exact
    frame = sync.add_image("right", 1 * S, "r1b")
    assert (frame.stamp_ns, frame.left_image, frame.right_image) == (1 * S, "l1", "r1b")
    assert (frame.left_info, frame.right_info) == ("li", "ri")


def test_approximate_picks_nearest_within_slop_and_drops_older():
    sync = StereoSynchronizer(slop_ns=10_000_000)
    sync.add_info("left", 0, "li")
    sync.add_info("right", 0, "ri")
    sync.add_image("right", 1 * S - 8_000_000, "r_far")
    sync.add_image("right", 1 * S + 3_000_000, "r_near")
    frame = sync.add_image("left", 1 * S, "l")
    assert frame.right_image == "r_near" and frame.stamp_ns == 1 * S
    assert sync.unmatched_images == 1  # r_far can never pair now
    assert sync.add_image("left", 2 * S, "l2") is None
    assert sync.add_image("right", 2 * S + 20_000_000, "r2") is None  # beyond slop


def test_queues_are_bounded():
    sync = StereoSynchronizer(queue_size=3)
    for index in range(10):
        sync.add_image("left", index * S, index)
    assert len(sync._images["left"]) == 3
    assert sync.unmatched_images == 7


def test_info_with_own_stamp_is_preferred_and_latest_is_latched():
    sync = StereoSynchronizer()
    sync.add_info("left", 1 * S, "li1")
    sync.add_info("right", 1 * S, "ri1")
    sync.add_info("left", 2 * S, "li2")
    sync.add_info("right", 2 * S, "ri2")
    sync.add_image("left", 1 * S, "l1")
    assert sync.add_image("right", 1 * S, "r1").left_info == "li1"


def test_waits_for_first_info_then_completes():
    sync = StereoSynchronizer()
    sync.add_image("left", 1 * S, "l1")
    assert sync.add_image("right", 1 * S, "r1") is None
    assert sync.waiting_for_info and sync.missing_info_sides() == ["left", "right"]
    assert sync.add_info("left", 1 * S, "li") is None
    frame = sync.add_info("right", 1 * S, "ri")
    assert frame.left_image == "l1" and not sync.waiting_for_info


def test_in_step_infos_are_awaited_then_latched_when_they_stop():
    sync = StereoSynchronizer()
    for stamp in (1 * S, 2 * S):
        sync.add_info("left", stamp, f"li{stamp}")
        sync.add_info("right", stamp, f"ri{stamp}")
        sync.add_image("left", stamp, "l")
        assert sync.add_image("right", stamp, "r").left_info == f"li{stamp}"
    # Images of stamp 3 arrive before their infos: the pair waits for them.
    sync.add_image("left", 3 * S, "l3")
    assert sync.add_image("right", 3 * S, "r3") is None
    sync.add_info("left", 3 * S, "li3")
    assert sync.add_info("right", 3 * S, "ri3").right_info == "ri3"
    # Infos stop: the waiting pair is flushed with the latched ones and later pairs do not wait.
    sync.add_image("left", 4 * S, "l4")
    assert sync.add_image("right", 4 * S, "r4") is None
    assert sync.flush_waiting().left_info == "li3"
    sync.add_image("left", 5 * S, "l5")
    assert sync.add_image("right", 5 * S, "r5").left_info == "li3"


def test_bad_arguments():
    with pytest.raises(ValueError):
        StereoSynchronizer(slop_ns=-1)
    with pytest.raises(ValueError):
        StereoSynchronizer(queue_size=0)
    with pytest.raises(ValueError, match="side"):
        StereoSynchronizer().add_image("middle", 0, None)


def test_unmatched_images_are_counted_per_side():
    """A lost right image leaves its left partner unmatched: the count names the side left over."""
    sync = StereoSynchronizer()
    sync.add_info("left", S // 2, "li")  # infos latched (their stamps match no image)
    sync.add_info("right", S // 2, "ri")
    for index in range(6):
        sync.add_image("left", index * S, f"l{index}")
        if index not in (1, 2):  # right images 1 and 2 lost in transport
            assert sync.add_image("right", index * S, f"r{index}") is not None
    assert sync.unmatched == {"left": 2, "right": 0} and sync.unmatched_images == 2
    sync.add_image("right", 7 * S, "r7")
    sync.add_image("right", 8 * S, "r8")
    sync.add_image("left", 8 * S, "l8")  # pairs with r8; r7 can never pair now
    assert sync.unmatched == {"left": 2, "right": 1}


def test_stamp_gaps_count_frames_missing_from_a_steady_stream():
    gaps = StampGaps()
    period = S // 30
    stamps = [index * period for index in range(40) if index not in (12, 20, 21, 22)]
    found = {stamp: gaps.observe(stamp) for stamp in stamps}
    assert found[13 * period] == 1 and found[23 * period] == 3 and gaps.missing == 4
    assert gaps.observe(5 * period) == 0 and gaps.observe(39 * period) == 0  # old and repeated stamps
    # A pause (a driver restarting: here 10 periods of silence) is not counted as lost frames.
    assert gaps.observe(49 * period) == 0 and gaps.missing == 4


def test_stamp_gaps_count_nothing_before_the_period_is_known_or_when_irregular():
    gaps = StampGaps()
    assert [gaps.observe(stamp) for stamp in (0, S, 5 * S)] == [0, 0, 0]  # two steps: no period yet
    irregular = StampGaps()  # no fixed rate: steps are not whole multiples of the shortest
    stamp = 0
    for step in (1.0, 1.37, 2.6, 1.9, 3.3, 1.15, 4.7, 2.2, 1.05, 3.85, 1.6, 2.45):
        stamp += int(step * S / 10)
        assert irregular.observe(stamp) == 0
    assert irregular.missing == 0 and irregular.steady_period() is None


def test_stamp_gaps_see_heavy_loss_and_count_what_came_before_the_period_was_known():
    """Three frames in four lost at 2 Hz: steps of 1-5 periods, the shortest is the period."""
    gaps = StampGaps()
    kept = [0, 1, 4, 6, 7, 10, 14, 15, 18, 19, 23, 27, 28]
    found = [gaps.observe(index * S // 2) for index in kept]
    assert gaps.missing == sum(b - a - 1 for a, b in zip(kept, kept[1:]) if b - a <= 5) == 16
    assert sum(found) == gaps.missing


def test_sequence_gaps_count_what_one_publisher_sent_and_we_never_got():
    gaps = SequenceGaps()
    assert [gaps.observe(n) for n in (7, 8, 11, 12, 20)] == [0, 0, 2, 0, 7]  # joined at 7: nothing before counts
    assert gaps.missing == 9
    assert [gaps.observe(n) for n in (1, 2, 4)] == [0, 0, 1]  # a restarted publisher counts from 1 again
    assert gaps.missing == 10
