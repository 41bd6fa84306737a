import pytest

from stereonet_ros.pipeline.sync import StereoSynchronizer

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
