"""The classical matcher's home (core/matcher.py): its confident pixels on a pair of known
disparity, and the guide's fixed fusion, exact where the hints are."""

import cv2
import numpy as np
import pytest

from stereonet_ros.core.matcher import MatcherSettings, confident_disparity, confident_from_raw, fuse_with_hints
from stereonet_ros.data.synthetic import SceneConfig, generate_pair


@pytest.fixture(scope="module")
def scene():
    return generate_pair(7, SceneConfig(height=96, width=160, max_disparity=24))


def test_fusion_takes_the_hints_where_they_are_and_the_network_elsewhere(scene):
    hints = confident_disparity(scene.left, scene.right, MatcherSettings(max_disparity=32))
    hinted = np.isfinite(hints)
    assert 0.3 < hinted.mean() < 1.0  # SGBM answers much of a textured scene, not all of it
    truth = scene.disparity_left
    visible = hinted & ~scene.occlusion_left
    # the hints are the scene's disparity: within 1 px at 85 % of the visible hinted pixels here (SGBM's
    # gross errors on this scene's repeated texture are the rest); a matcher wrong on half would be 50 %
    assert (np.abs(hints[visible] - truth[visible]) < 1.0).mean() > 0.8
    network = np.full(hints.shape, 50.0, np.float32)  # a network far off everywhere
    fused = fuse_with_hints(network, hints, occlusions=False)
    assert fused.dtype == np.float32
    np.testing.assert_array_equal(fused[hinted], hints[hinted].astype(np.float32))
    np.testing.assert_array_equal(fused[~hinted], network[~hinted])


def test_a_blank_pair_leaves_the_networks_answer():
    """The matcher finds nothing on a blank image: the fusion is the network's disparity."""
    blank = np.full((64, 96), 128, np.uint8)
    hints = confident_disparity(blank, blank, MatcherSettings(max_disparity=32))
    assert not np.isfinite(hints).any()
    network = np.random.default_rng(0).uniform(0, 30, hints.shape).astype(np.float32)
    np.testing.assert_array_equal(fuse_with_hints(network, hints), network)


def test_hints_of_another_size_are_refused():
    with pytest.raises(ValueError, match="do not match"):
        fuse_with_hints(np.zeros((4, 6), np.float32), np.zeros((4, 5), np.float32))


def test_the_guides_matcher_answers_the_leftmost_columns_too(scene):
    """SGBM leaves its first numDisparities columns empty; with pad_left (the guide's matcher) they
    are matched, as precisely as the rest, and the teacher's settings and cache keys are unchanged."""
    from stereonet_ros.core.matcher import guide_matcher
    plain = confident_disparity(scene.left, scene.right, MatcherSettings(max_disparity=32))
    padded = confident_disparity(scene.left, scene.right, guide_matcher(32))
    band = np.zeros(plain.shape, bool)
    band[:, :32] = True
    assert not np.isfinite(plain[band]).any() and np.isfinite(padded[band]).mean() > 0.3
    visible = np.isfinite(padded) & band & ~scene.occlusion_left
    assert (np.abs(padded[visible] - scene.disparity_left[visible]) < 1.0).mean() > 0.95  # 98.8 % here
    both = np.isfinite(plain) & np.isfinite(padded)
    assert (np.abs(plain[both] - padded[both]) < 0.5).mean() > 0.98  # elsewhere the same matcher: 99.3 %
    assert "pad_left" not in MatcherSettings().key() and "pad_left" in guide_matcher(32).key()


def test_occlusion_like_holes_take_the_background_and_other_holes_stay():
    from stereonet_ros.core.matcher import occlusion_fill
    nan = np.nan
    hints = np.array([[10, 10, nan, nan, 20, 20, *([nan] * 10), 12],  # 2 px before a 10 px jump; then a fall
                      [20, 20, nan, nan, 10, 10, *([nan] * 10), 10.5],  # a fall; then a jump under 1 px
                      [nan, nan, 10, 10, 10, 10, *([nan] * 10), 11.5]], np.float32)  # nothing left; 10 px > 1.5 + 8
    filled = occlusion_fill(hints, margin_px=8.0)
    np.testing.assert_array_equal(filled[0, 2:4], [10, 10])
    assert np.isfinite(filled).sum() == 2
    network = np.full(hints.shape, 99.0, np.float32)
    fused = fuse_with_hints(network, hints)
    np.testing.assert_array_equal(fused[0, :6], [10, 10, 10, 10, 20, 20])
    np.testing.assert_array_equal(fuse_with_hints(network, hints, occlusions=False)[0, 2:4], [99, 99])


def _pair_with_a_false_band_match(false_d: int = 2, copy: int = 20, wall_d: int = 24):
    """A textured wall at ``wall_d`` px; the left view's first ``wall_d`` columns are out of the
    right view, and there columns false_d .. false_d + copy - 1 repeat the right view's first
    ``copy`` columns: a match at false_d px the right view does not confirm (its own pixels there
    are the wall's, at wall_d px). (64, 160) grey uint8 views."""
    rng = np.random.default_rng(2)
    height, width = 64, 160
    noise = (rng.random((height, width + wall_d)) * 255).astype(np.float32)
    texture = cv2.GaussianBlur(noise, (3, 3), 0).clip(0, 255).astype(np.uint8)
    right, left = texture[:, wall_d:wall_d + width].copy(), texture[:, :width].copy()
    left[:, false_d:false_d + copy] = right[:, :copy]
    return left, right


def test_the_band_refuses_matches_the_right_view_does_not_confirm():
    """Issue 48 item 4 (the bundled bedroom pair's streak): without the band's refusal the padded
    matcher keeps the false 2 px matches (about 130 px here) and the occlusion fill spreads them
    along the rows (about 700 px); with it, neither, while the band's true matches stay. The
    teacher (no pad_left) and its cache keys are unchanged."""
    from stereonet_ros.core.matcher import guide_matcher, make_sgbm, occlusion_fill
    left, right = _pair_with_a_false_band_match()
    hints = confident_disparity(left, right, guide_matcher(48))
    assert not (hints[:, :24] < 4).any()  # out of the right view: no small disparity is true there
    assert not (occlusion_fill(hints) < 4).any()  # so nothing near 0 px is spread along a row
    wall = hints[:, 24:48]  # the band's columns that the right view sees: the wall, at 24 px
    assert np.isfinite(wall).mean() > 0.8 and (np.abs(wall[np.isfinite(wall)] - 24) < 1).all()
    teacher = confident_disparity(left, right, MatcherSettings(max_disparity=48))
    np.testing.assert_array_equal(teacher, confident_from_raw(make_sgbm(48, uniqueness=15).compute(left, right)))
    assert MatcherSettings().key() == ('{"block_size": 5, "left_right_px": 1, "max_disparity": 192, '
                                       '"speckle_range": 2, "speckle_window": 100, "uniqueness": 15}')


def test_a_match_landing_in_the_right_views_first_columns_is_refused_unless_the_right_view_confirms():
    """Just right of the band (x >= search), a false match whose right-view pixel lies in the right
    view's first columns (x - d < search) shares the extension's costs as the band's do: the left
    view's columns 48..67 repeat the right view's 2..21 (a match at 46 px the right view does not
    confirm: its own pixels there are the wall's, at 24 px). Before the refusal reached these
    matches about 620 of the 1280 were kept; the wall beside them stays."""
    from stereonet_ros.core.matcher import guide_matcher
    left, right = _pair_with_a_false_band_match()  # the band's own false match, as above
    left[:, 48:68] = right[:, 2:22]
    hints = confident_disparity(left, right, guide_matcher(48))
    assert not (np.abs(hints[:, 48:68] - 46) < 1).any()
    wall = hints[:, 70:]
    assert np.isfinite(wall).mean() > 0.8 and (np.abs(wall[np.isfinite(wall)] - 24) < 1).mean() > 0.99


def test_the_bundled_pair_has_no_far_end_hints_beside_the_band():
    """The bundled bedroom pair (640x480, the guide's range 192): SGBM matched a bare wall at 191 px,
    the far end of its range, in a column at x = 192 (rows 160-196); the snap spread those rows'
    network values as a bar across the README's picture. The right view does not confirm them."""
    from stereonet_ros.core.guide import served_hints
    from stereonet_ros.data.sample import load_sample_pair
    sample = load_sample_pair()
    hints = served_hints(sample.left, sample.right, max_disparity=192)
    assert 0.55 < np.isfinite(hints).mean() < 0.65  # 60.3 % of the pair hinted
    near_end = hints[:, 192:200] > 180
    assert not near_end.any(), np.argwhere(near_end)[:5]
