"""Tests of video tag tracking (gaptrack.tags.track)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gaptrack.errors import ConfigError, InputError
from gaptrack.io.media import iter_frames
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import ANIMAL
from gaptrack.synth.studio import RenderSettings, render_trial
from gaptrack.synth.trial import TrialSpec
from gaptrack.tags.detect import detect
from gaptrack.tags.track import track
from tests.test_detect import IDS, finish, render, square


@pytest.fixture(scope="module")
def trial_frames(tmp_path_factory) -> list[np.ndarray]:
    """24 frames of a clean studio animal trial (one dorsal camera), read back from its
    video: the tracking tests need the tag readable in every frame, which the realistic
    animal's antenna prevents for part of each stride, and no other tag (no track
    markers)."""
    out = tmp_path_factory.mktemp("trial")
    camera = ANIMAL.cameras()[0]
    spec = TrialSpec(gap_length_m=0.025, speed_m_s=ANIMAL.speed_m_s, n_frames=24)
    render_trial(ANIMAL, spec, out, "t", [camera],
                 RenderSettings(supersample=2, hazards=Hazards.none(), track_markers=False),
                 force=True)
    return [frame for _, frame in iter_frames(out / f"{camera.name}.mp4")]


def test_track_matches_full_frame_detection(trial_frames):
    full = [detect(f) for f in trial_frames]
    tracked = list(track(trial_frames, redetect_every=10))
    assert len(tracked) == len(trial_frames)
    assert all(dets for dets in full)  # the tag is seen in every frame
    for a, b in zip(full, tracked, strict=True):
        assert [d.tag_id for d in b] == [d.tag_id for d in a] == [ANIMAL.body.tag_id]
        for da, db in zip(a, b, strict=True):
            np.testing.assert_allclose(db.corners, da.corners, atol=0.01)


def _count_batched(monkeypatch) -> list[int]:
    """Patch the batch step to record how many frames each call did."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")
    done: list[int] = []
    real = module._follow_batch
    monkeypatch.setattr(module, "_follow_batch",
                        lambda frames, *a: done.append(len(out := real(frames, *a))) or out)
    return done


def test_batches_match_frame_by_frame_tracking(trial_frames, monkeypatch):
    single = list(track(trial_frames, batch_frames=1))
    done = _count_batched(monkeypatch)
    batched = list(track(trial_frames, batch_frames=4))
    assert sum(done) >= len(trial_frames) - 2  # all but the first frames, in batches
    for a, b in zip(single, batched, strict=True):
        assert [d.tag_id for d in b] == [d.tag_id for d in a] == [ANIMAL.body.tag_id]
        np.testing.assert_allclose(b[0].corners, a[0].corners, atol=0.01)
        assert b[0].quality == pytest.approx(a[0].quality, abs=0.02)


def test_batches_at_the_frame_edge_match_full_frame_detection(monkeypatch):
    """A tag drifting out of the frame: the batch crops extend past the edge."""
    rng = np.random.default_rng(3)
    tag_id = int(IDS[42])
    corners = square(rng, 40, (40, 120), 0.4, 0.05)
    frames = [finish(render(tag_id, corners + k * np.array([-1.5, 0.4]),
                            np.full((240, 320), 170.0)), rng, 2.0, 0.5) for k in range(12)]
    done = _count_batched(monkeypatch)
    tracked = list(track(frames, batch_frames=4))
    assert sum(done) >= 6
    for frame, dets in zip(frames, tracked, strict=True):
        full = detect(frame)
        assert [d.tag_id for d in dets] == [d.tag_id for d in full]
        for a, b in zip(full, dets, strict=True):
            np.testing.assert_allclose(b.corners, a.corners, atol=0.01)


def test_track_recovers_a_lost_tag_and_accepts_any_iterable(trial_frames):
    blank = np.full_like(trial_frames[0], 128)
    frames = [*trial_frames[:3], blank, *trial_frames[3:6]]
    out = list(track(iter(frames), redetect_every=100))
    assert [len(d) for d in out] == [1, 1, 1, 0, 1, 1, 1]
    np.testing.assert_allclose(out[4][0].corners, detect(frames[4])[0].corners, atol=0.01)


def test_windows_of_several_tags_match_full_frame_detection():
    """Three drifting tags, two of them close enough for their windows to merge; the
    candidates of all windows are verified in one batch."""
    rng = np.random.default_rng(8)
    ids = [int(i) for i in IDS[[5, 700, 3000]]]
    base = [square(rng, side, centre, rng.uniform(0, 6.3), 0.05)
            for side, centre in ((40, (90, 100)), (24, (150, 110)), (60, (300, 200)))]
    frames = []
    for k in range(8):
        img = np.full((300, 420), 170.0)
        for tag_id, corners in zip(ids, base, strict=True):
            img = render(tag_id, corners + k * np.array([0.6, -0.35]), img)
        frames.append(finish(img, rng, 2.0, 0.5))
    for frame, dets in zip(frames, track(frames, redetect_every=8), strict=True):
        full = detect(frame)
        assert [d.tag_id for d in dets] == [d.tag_id for d in full] == sorted(ids)
        for a, b in zip(full, dets, strict=True):
            np.testing.assert_allclose(b.corners, a.corners, atol=0.01)


@pytest.mark.parametrize("static", [False, True])
def test_empty_stretches_are_searched_sparsely_with_full_frame_results(trial_frames,
                                                                     monkeypatch, static):
    """Blank frames before, between and after the tag: every frame's result equals
    full-frame detection, but many blank frames are never searched, and none that has
    not changed since the last search."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")

    def blank(k: int) -> np.ndarray:  # uniform; a new brightness every frame unless static
        return np.full_like(trial_frames[0], 128 if static else 30 + 37 * k % 200)

    frames = ([blank(k) for k in range(20)] + trial_frames[:5]
              + [blank(k) for k in range(25, 37)] + trial_frames[5:12]
              + [blank(k) for k in range(44, 54)])
    full = [detect(f) for f in frames]
    searches = []
    real = module._detect_grey
    monkeypatch.setattr(module, "_detect_grey", lambda *a: searches.append(1) or real(*a))
    out = list(track(frames, empty_every=4))
    assert [[d.tag_id for d in ds] for ds in out] == [[d.tag_id for d in ds] for ds in full]
    for a, b in zip(full, out, strict=True):
        for da, db in zip(a, b, strict=True):
            np.testing.assert_allclose(db.corners, da.corners, atol=0.01)
    if static:
        # as below, but the sparse frames of a stretch are searched only for changes:
        # none, except where the tag's frame follows the blank ones (all changed)
        assert len(searches) == (4 + 0 + 1) + (4 + 0 + 1) + (4 + 0 + 1)
    else:
        # the first 4 frames of each blank stretch, then every 4th frame, and the search
        # that finds the tag again (the 3 frames skipped before it are tracked backwards
        # from there); at the end, the last of the skipped frames. Stretches 20, 12, 10:
        # 4+4+1, 4+2+1 and 4+1+1; tag frames between are tracked
        assert len(searches) == 9 + 7 + 6


def test_a_tag_entering_a_static_scene_is_found_where_it_changed(monkeypatch):
    """On a still textured background, empty-stretch frames are searched only around
    what changed: the tag sliding in is found there, as full-frame detection finds it."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")
    rng = np.random.default_rng(11)
    background = cv2.GaussianBlur(rng.uniform(90, 200, (360, 480)), (0, 0), 1.5)
    tag_id = int(IDS[77])
    corners = square(rng, 36, (0, 200), 0.3, 0.04)
    frames = [finish(background.copy(), rng, 1.0) for _ in range(12)]
    frames += [finish(render(tag_id, corners + np.array([8.0 * k, 0.0]), background), rng, 1.0)
               for k in range(1, 14)]
    calls = {"full": [], "changed": []}
    real_full, real_changes = module._detect_grey, module._search_changes
    monkeypatch.setattr(module, "_detect_grey", lambda *a: calls["full"].append(
        out := real_full(*a)) or out)
    monkeypatch.setattr(module, "_search_changes", lambda *a: calls["changed"].append(
        out := real_changes(*a)) or out)
    tracked = list(track(frames, empty_every=2))  # frames 0, 1 searched whole, then 3, 5, ...
    for frame, dets in zip(frames, tracked, strict=True):
        full = detect(frame)
        assert [d.tag_id for d in dets] == [d.tag_id for d in full]
        for a, b in zip(full, dets, strict=True):
            np.testing.assert_allclose(b.corners, a.corners, atol=0.01)
    # only the first two frames were searched whole to find tags; a skipped frame before
    # the first sighting, where following the tag back fails, is searched whole to
    # confirm that it shows none
    assert any(tracked) and 2 <= len(calls["full"]) <= 3
    assert not any(found for found, _ in calls["full"])
    assert any(found for found in calls["changed"])  # the tag was found by a window search


def test_a_still_empty_scene_is_still_searched_whole_every_redetect_every_frames(
        monkeypatch):
    """A region that never changes is searched again in full at the regular cadence (a
    tag there that the change search could miss is found within ``N + K`` frames)."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")
    frames = [np.full((120, 160), 128, np.uint8) for _ in range(80)]
    index = {id(f): k for k, f in enumerate(frames)}
    searched = []
    real = module._detect_grey
    # grey uint8 frames are searched as they are (no copy): the array names the frame
    monkeypatch.setattr(module, "_detect_grey",
                        lambda grey, *a: searched.append(index[id(grey)]) or real(grey, *a))
    assert [len(d) for d in track(frames, redetect_every=25, empty_every=5)] == [0] * 80
    assert searched[0] == 0 and len(searched) >= 3 and np.diff(searched).max() <= 25 + 5


def test_a_still_tag_missed_once_is_searched_whole_again(trial_frames, monkeypatch):
    """A tag appears and stays still, and its first search fails to read it: the next
    frame is searched in full again (not only for changes since that search), as every
    frame is until ``empty_every`` searches in a row found nothing."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")
    blank = np.full_like(trial_frames[0], 128)
    frames = [blank, blank] + [trial_frames[0]] * 8  # the tag, still, from frame 2
    real, calls = module._detect_grey, []

    def flaky(*a):
        calls.append(1)
        return ([], real(*a)[1]) if len(calls) == 3 else real(*a)  # frame 2 misses it

    monkeypatch.setattr(module, "_detect_grey", flaky)
    out = list(track(frames, empty_every=4))
    assert [len(d) for d in out] == [0, 0, 0] + [1] * 7


def test_change_search_reach_and_reference_updates(monkeypatch):
    """After a large tag is lost the change search reaches 1.5 tag sides around a change;
    a blob that moves in and stops is searched while it moves, then no longer."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")
    rng = np.random.default_rng(5)
    background = cv2.GaussianBlur(rng.uniform(90, 200, (480, 640)), (0, 0), 1.5)
    side = 120.0
    tag = render(int(IDS[9]), square(rng, side, (320, 240), 0.2, 0.0), background)
    frames = [finish(tag, rng, 1.0) for _ in range(3)]  # the tag, then it is gone
    for k in range(30):  # a dark blob slides in from the left, stops at frame 10
        img = background.copy()
        x = 10 + 15 * min(k, 10)
        img[200:240, x:x + 40] = 30.0
        frames.append(finish(img, rng, 1.0))
    seen = []
    real = module._changed_windows
    monkeypatch.setattr(module, "_changed_windows", lambda grey, ref, sigma, margin, align:
                        seen.append((margin, out := real(grey, ref, sigma, margin, align)))
                        or out)
    out = list(track(frames, empty_every=2, redetect_every=100))
    assert [len(d) for d in out[:3]] == [1, 1, 1] and not any(out[3:])
    margins = {m for m, _ in seen}
    assert len(margins) == 1 and abs(margins.pop() - 1.5 * side) < 0.1 * side
    assert any(w for _, w in seen[:3])  # the moving blob was searched around
    assert seen[-1][1] == [] and seen[-2][1] == []  # once still, nothing changed


def test_frames_of_changing_shape_and_non_frames(trial_frames):
    """Any iterable of frames: a shorter frame inside a batch is tracked as detect sees
    it, and an item that is not a frame (even None) is an error, not the end."""
    rng = np.random.default_rng(4)
    corners = square(rng, 40, (150, 195), 0.3, 0.03)  # the crops reach past the bottom
    frames = [finish(render(int(IDS[31]), corners + k * np.array([0.8, -0.5]),
                            np.full((240, 320), 170.0)), rng, 2.0, 0.5) for k in range(6)]
    frames[2] = frames[2][:-2]
    for frame, dets in zip(frames, track(frames), strict=True):
        full = detect(frame)
        assert [d.tag_id for d in dets] == [d.tag_id for d in full]
        for a, b in zip(full, dets, strict=True):
            np.testing.assert_allclose(b.corners, a.corners, atol=0.01)
    with pytest.raises(InputError):
        list(track([trial_frames[0], None, trial_frames[1]], batch_frames=1))
    with pytest.raises(InputError):
        list(track([trial_frames[0], np.zeros(5, np.uint8)]))


def test_colour_and_16_bit_frames_track_as_grey(trial_frames):
    """BGR frames go through the batches and the change search as grey ones do; 16-bit
    frames (converted whole) are searched in full; the results agree."""
    blank = np.full_like(trial_frames[0], 128)
    grey = [blank] * 8 + list(trial_frames[:8])
    expected = list(track(grey, empty_every=2))
    for frames in ([cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in grey],
                   [f.astype(np.uint16) * 16 for f in grey]):
        for a, b in zip(expected, track(frames, empty_every=2), strict=True):
            assert [d.tag_id for d in b] == [d.tag_id for d in a]
            for da, db in zip(a, b, strict=True):
                np.testing.assert_allclose(db.corners, da.corners, atol=0.01)
    assert sum(map(len, expected)) == 8


def test_batches_stay_within_opencvs_image_height(trial_frames, monkeypatch):
    """A batch whose stacked crops would exceed cv2.remap's row limit is cut short (the
    limit lowered here, so that only two crops fit); the results do not change."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")
    expected = list(track(trial_frames[:12], batch_frames=1))
    done = _count_batched(monkeypatch)
    real = module._decode
    rows = []
    monkeypatch.setattr(module, "_decode", lambda grey, *a, **k: rows.append(grey.shape[0])
                        or real(grey, *a, **k))
    side = max(np.ptp(d.corners[:, 1]) for ds in expected for d in ds)
    monkeypatch.setattr(module, "_REMAP_ROWS", int(2 * (3 * side + 60)))
    out = list(track(trial_frames[:12], batch_frames=4))
    assert max(done) <= 2 < 4 and max(rows) < module._REMAP_ROWS
    for a, b in zip(expected, out, strict=True):
        assert [d.tag_id for d in b] == [d.tag_id for d in a]
        np.testing.assert_allclose(b[0].corners, a[0].corners, atol=0.01)


def test_a_tag_entering_among_skipped_frames_is_followed_back_to_its_first_frame(
        trial_frames, monkeypatch):
    """Blank frames 0-8, the tag from frame 9: frames 0-3 and 7 are searched (empty; 7
    only for changes since frame 3, and there are none), 8-10 skipped; frame 11 changed
    whole and finds the tag, which is tracked back through 10 and 9; at 8 tracking fails,
    a full search shows nothing, and the results equal full-frame detection in every
    frame."""
    import importlib

    module = importlib.import_module("gaptrack.tags.track")
    blank = np.full_like(trial_frames[0], 128)
    frames = [blank] * 9 + trial_frames[:6]
    full = [detect(f) for f in frames]
    searches = []
    real = module._detect_grey
    monkeypatch.setattr(module, "_detect_grey", lambda *a: searches.append(1) or real(*a))
    out = list(track(frames, empty_every=4))
    assert [len(d) for d in out] == [len(d) for d in full] == [0] * 9 + [1] * 6
    for a, b in zip(full[9:], out[9:], strict=True):
        np.testing.assert_allclose(b[0].corners, a[0].corners, atol=0.01)
    assert len(searches) == 4 + 1 + 1  # frames 0-3, 11 and 8


def test_no_periodic_search_while_every_listed_id_is_tracked(trial_frames, monkeypatch):
    """With a code list of the one tag in view, only the first frame is searched in full;
    with the master list one frame in every ``redetect_every`` is."""
    import importlib

    from gaptrack.tags.codebook import Codebook

    module = importlib.import_module("gaptrack.tags.track")
    searches = []
    real = module._detect_grey
    monkeypatch.setattr(module, "_detect_grey", lambda *a: searches.append(1) or real(*a))
    own = list(track(trial_frames, codebook=Codebook([ANIMAL.body.tag_id]), redetect_every=5))
    assert len(searches) == 1
    searches.clear()
    master = list(track(trial_frames, redetect_every=5))
    assert len(searches) == len(range(0, len(trial_frames), 5))
    for a, b in zip(master, own, strict=True):
        assert [d.tag_id for d in a] == [d.tag_id for d in b] == [ANIMAL.body.tag_id]
        np.testing.assert_allclose(b[0].corners, a[0].corners, atol=0.02)


@pytest.mark.parametrize("kwargs", [{"redetect_every": 0}, {"redetect_every": 2.5},
                                    {"empty_every": 0}, {"batch_frames": 0},
                                    {"batch_frames": 1.5},
                                    {"window_scale": 0.0}, {"min_side_px": -1}])
def test_bad_options_raise_before_reading(kwargs):
    with pytest.raises(ConfigError):
        track([], **kwargs)
