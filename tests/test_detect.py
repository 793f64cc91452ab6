"""Tests of the single-frame BEEtag detector (gaptrack.tags.detect)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gaptrack.errors import InputError
from gaptrack.tags.codebook import Codebook, code_list, tag_image
from gaptrack.tags.detect import Detection, detect

REAL = Path(__file__).parents[1] / ".." / "shared" / "fixtures" / "real"
SS = 4  # supersampling factor of the synthetic renderer
CELL = 16  # source px per cell


def render(
    tag_id: int,
    corners: np.ndarray,
    background: np.ndarray,
    *,
    black: float = 20.0,
    white: float = 230.0,
) -> np.ndarray:
    """Paint a tag (one white margin cell) whose outer black corners land on ``corners``.

    Pixel centres are integers: source cell k spans [k c - 0.5, (k + 1) c - 0.5], so the
    black square spans [c - 0.5, 10 c - 0.5]. The warp runs at SS x resolution, where
    low-res pixel u has centre SS u + (SS - 1) / 2, and is area-averaged back down.
    """
    cells = tag_image(tag_id, margin_cells=1).astype(np.float32)
    src_img = black + (white - black) * np.kron(cells, np.ones((CELL, CELL), np.float32))
    lo, hi = CELL - 0.5, 10 * CELL - 0.5
    src = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
    dst = (SS * corners + (SS - 1) / 2).astype(np.float32)
    hom = cv2.getPerspectiveTransform(src, dst)
    h, w = background.shape
    size = (w * SS, h * SS)
    tag = cv2.warpPerspective(src_img, hom, size, flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.ones_like(src_img), hom, size, flags=cv2.INTER_LINEAR)
    up = cv2.resize(background.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
    up = np.where(mask > 0.5, tag, up)
    return cv2.resize(up, (w, h), interpolation=cv2.INTER_AREA)


def square(rng: np.random.Generator, side: float, centre, angle: float, persp: float):
    """Corners (4, 2) of a rotated square with random perspective-like jitter."""
    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2
    c, s = np.cos(angle), np.sin(angle)
    pts = sq @ np.array([[c, -s], [s, c]]).T
    return pts + rng.uniform(-persp, persp, (4, 2)) * side + np.asarray(centre, float)


def finish(img: np.ndarray, rng, noise: float = 0.0, blur: float = 0.0) -> np.ndarray:
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return (img + rng.normal(0.0, noise, img.shape)).clip(0, 255).astype(np.uint8)


IDS = code_list("master")


def one_tag(rng, side, angle, persp=0.06, noise=2.0, blur=0.0, bg=180.0):
    tag_id = int(rng.choice(IDS))
    n = int(2 * side + 40)
    corners = square(
        rng, side, (n / 2 + rng.uniform(-2, 2), n / 2 + rng.uniform(-2, 2)), angle, persp
    )
    img = render(tag_id, corners, np.full((n, n), bg))
    return tag_id, corners, finish(img, rng, noise, blur)


@pytest.mark.parametrize("side", [14, 20, 30, 60, 120, 200])
def test_ids_corner_order_and_accuracy(side):
    rng = np.random.default_rng(side)
    errors = []
    for k in range(12):
        angle = k * np.pi / 2 if k < 4 else rng.uniform(0, 2 * np.pi)
        blur = 0.0 if side < 20 else 0.6
        tag_id, corners, img = one_tag(rng, side, angle, blur=blur)
        found = detect(img)
        assert [d.tag_id for d in found] == [tag_id]
        d = found[0]
        assert isinstance(d, Detection) and d.corners.shape == (4, 2) and d.hamming == 0
        assert 0.5 <= d.quality <= 1.0
        err = np.linalg.norm(d.corners - corners, axis=1)  # same order, not any rotation
        assert err.max() < 0.5
        errors.append(err)
        true_front = 0.5 * (corners[1] + corners[2]) - corners.mean(0)
        assert np.dot(d.front_direction, true_front / np.linalg.norm(true_front)) > 0.99
        np.testing.assert_allclose(d.centre, corners.mean(0), atol=0.1 * side)
    rms = np.sqrt(np.mean(np.square(errors)))
    assert rms < (0.1 if side >= 30 else 0.15)


def test_subpixel_accuracy_30px_noise2():
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(25):
        _, corners, img = one_tag(rng, 30 + rng.uniform(0, 5), rng.uniform(0, 6.3), blur=0.7)
        (d,) = detect(img)
        errors.append(d.corners - corners)
    assert np.sqrt(np.mean(np.sum(np.square(errors), axis=-1))) <= 0.1


def test_several_tags_in_one_frame_and_input_kinds():
    rng = np.random.default_rng(3)
    img = np.full((300, 400), 150.0)
    truth = {}
    for i, tag_id in enumerate(IDS[[10, 500, 4000]]):
        corners = square(rng, 50, (80 + 120 * i, 150), rng.uniform(0, 6.3), 0.05)
        img = render(int(tag_id), corners, img)
        truth[int(tag_id)] = corners
    grey = finish(img, rng, 2.0)
    for frame in (grey, cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), grey.astype(np.uint16) * 16):
        found = detect(frame)
        assert sorted(d.tag_id for d in found) == sorted(truth)
        for d in found:
            assert np.abs(d.corners - truth[d.tag_id]).max() < 0.3


def test_bit_errors_corrected_but_never_a_wrong_id():
    rng = np.random.default_rng(11)
    book = Codebook.named("rotation-safe")
    ids = code_list("rotation-safe")
    for _ in range(10):
        tag_id = int(rng.choice(ids))
        n = 120
        corners = square(rng, 60, (60, 60), rng.uniform(0, 6.3), 0.03)
        img = render(tag_id, corners, np.full((n, n), 200.0))
        cells = rng.choice(25, size=2, replace=False)
        hom = cv2.getPerspectiveTransform(
            np.array([[0, 0], [9, 0], [9, 9], [0, 9]], np.float32), corners.astype(np.float32)
        )
        for k, c in enumerate(cells):
            r, col = divmod(int(c), 5)
            centre = cv2.perspectiveTransform(np.array([[[col + 2.5, r + 2.5]]], np.float32), hom)
            u, v = centre[0, 0].astype(int)
            patch = img[v - 1 : v + 2, u - 1 : u + 2]
            flipped = np.where(patch.mean() > 125, 20.0, 230.0)
            if k == 0:
                one = img.copy()
                one[v - 1 : v + 2, u - 1 : u + 2] = flipped
            img[v - 1 : v + 2, u - 1 : u + 2] = flipped
        # one confidently wrong bit: not corrected (never flip a clear bit) or correct ID
        for frame in (one, img):
            found = detect(finish(frame, rng, 2.0), codebook=book)
            assert all(d.tag_id == tag_id for d in found)


def test_tag_darker_than_its_surroundings():
    """A tag in shade on bright ground: its white margin is darker than the local mean,
    joins the black ring in the binary image, and the outline must be cut back by 9/11."""
    rng = np.random.default_rng(4)
    for _ in range(12):
        side = rng.uniform(16, 60)
        tag_id = int(rng.choice(IDS))
        n = int(2 * side + 40)
        corners = square(rng, side, (n / 2, n / 2), rng.uniform(0, 6.3), 0.08)
        img = render(tag_id, corners, np.full((n, n), 200.0), black=10.0, white=90.0)
        found = detect(finish(img, rng, 2.0, 0.6))
        assert [d.tag_id for d in found] == [tag_id]
        assert np.abs(found[0].corners - corners).max() < 0.5


def _cell_centre(corners: np.ndarray, col: float, row: float) -> tuple[int, int]:
    hom = cv2.getPerspectiveTransform(
        np.array([[0, 0], [9, 0], [9, 9], [0, 9]], np.float32), corners.astype(np.float32)
    )
    u, v = cv2.perspectiveTransform(np.array([[[col, row]]], np.float32), hom)[0, 0]
    return round(float(u)), round(float(v))


def test_one_occluded_ring_cell_is_tolerated_but_never_with_a_corrected_bit():
    rng = np.random.default_rng(21)
    book = Codebook.named("rotation-safe")
    ids = code_list("rotation-safe")
    for _ in range(6):
        tag_id = int(rng.choice(ids))
        corners = square(rng, 60, (60, 60), rng.uniform(0, 6.3), 0.03)
        clean = render(tag_id, corners, np.full((120, 120), 150.0))
        # a corner of the black ring hidden by grey ground (a tag dipping below it)
        occluded = clean.copy()
        u, v = _cell_centre(corners, 0.5, 0.5)
        occluded[v - 3 : v + 4, u - 3 : u + 4] = 150.0
        (d,) = detect(finish(occluded, rng, 2.0), codebook=book)
        assert d.tag_id == tag_id and d.hamming == 0 and d.quality < 0.5
        # a second defect: a flipped code bit is not corrected on a defective ring
        u, v = _cell_centre(corners, 4.5, 4.5)
        patch = occluded[v - 1 : v + 2, u - 1 : u + 2]
        occluded[v - 1 : v + 2, u - 1 : u + 2] = np.where(patch.mean() > 125, 20.0, 230.0)
        assert all(d.tag_id == tag_id and d.hamming == 0
                   for d in detect(finish(occluded, rng, 2.0), codebook=book))
        # two hidden ring corners: not a tag
        u, v = _cell_centre(corners, 8.5, 8.5)
        two = clean.copy()
        for uu, vv in (_cell_centre(corners, 0.5, 0.5), (u, v)):
            two[vv - 3 : vv + 4, uu - 3 : uu + 4] = 150.0
        assert detect(finish(two, rng, 2.0), codebook=book) == []


def test_no_false_positives_on_noise_and_texture():
    rng = np.random.default_rng(5)
    books = [Codebook.named("master"), Codebook.named("rotation-safe")]
    for i in range(200):
        if i % 2:
            img = rng.integers(0, 256, (160, 200), dtype=np.uint8)
        else:
            coarse = rng.integers(0, 256, (rng.integers(5, 40), rng.integers(5, 40)))
            img = cv2.resize(coarse.astype(np.uint8), (200, 160), interpolation=cv2.INTER_NEAREST)
            img = finish(img.astype(np.float32), rng, 3.0, rng.uniform(0, 1.5))
        assert detect(img, codebook=books[i % 4 // 2]) == []


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((20, 20, 2), np.uint8),
        np.zeros((20, 20), np.float32),
        np.zeros((0, 0), np.uint8),
        np.zeros((2, 20, 20, 3), np.uint8),
        [[0, 1], [2, 3]],
    ],
)
def test_bad_input_raises(bad):
    with pytest.raises(InputError):
        detect(bad)


def _real(name: str) -> Path:
    path = REAL / "beetag" / name
    if not path.exists():
        pytest.skip(f"real fixtures absent ({REAL})")
    return path


def test_real_bumblebee_scale_example():
    img = cv2.imread(str(_real("scaleExample.png")), cv2.IMREAD_UNCHANGED)
    found = detect(img)
    assert [d.tag_id for d in found] == [2615]
    side = np.linalg.norm(found[0].corners - np.roll(found[0].corners, -1, axis=0), axis=1)
    assert 40 < side.mean() < 60


def test_real_bumblebee_read_as_grey():
    img = cv2.imread(str(_real("scaleExample.png")), cv2.IMREAD_GRAYSCALE)
    assert [d.tag_id for d in detect(img)] == [2615]


def test_real_bumblebee_cut_at_its_border_on_a_dark_body_in_dim_light():
    """The real tag with everything outside its black square painted as dark as the ring
    (a tag cut at its border, glued on a dark body), then dimmed to grey levels 16-91 as
    in a dim arena: only the white square stands out, and it is found."""
    img = cv2.imread(str(_real("scaleExample.png")), cv2.IMREAD_GRAYSCALE)
    corners = detect(img)[0].corners
    inside = np.zeros(img.shape, np.uint8)
    cv2.fillConvexPoly(inside, np.round(corners * 16).astype(np.int32), 1, cv2.LINE_AA, 4)
    rng = np.random.default_rng(3)
    ring_level = np.percentile(img[inside > 0], 5)
    body = ring_level + rng.normal(0.0, 2.0, img.shape)
    cut = np.where(inside > 0, img, body)
    lo, hi = np.percentile(img, [1, 99.9])
    dim = (16 + (cut - lo) * (91 - 16) / (hi - lo)).clip(0, 255).astype(np.uint8)
    found = detect(dim)
    assert [d.tag_id for d in found] == [2615]
    assert np.abs(found[0].corners - corners).max() < 1.0


def test_real_keyed_sheet_0_99():
    pdfium = pytest.importorskip("pypdfium2")
    pdf = pdfium.PdfDocument(str(_real("0-99keyed.pdf")))
    img = pdf[0].render(scale=2, grayscale=True).to_numpy()
    img = img[..., 0] if img.ndim == 3 else img
    # the sheet's labels are the IDs themselves, which are rotation-safe[0:100]
    labelled = code_list("rotation-safe")[:100]
    found = detect(img, codebook="rotation-safe")
    assert sorted(d.tag_id for d in found) == labelled.tolist()
    # 8 of them (135, 136, 228, 235, 260, 267, 359, 360) are not in the master list
    in_master = labelled[np.isin(labelled, code_list("master"))]
    found = detect(img, codebook="master")
    assert sorted(d.tag_id for d in found) == in_master.tolist()
    assert all(d.hamming == 0 and d.quality > 0.9 for d in found)
    # printed upright: the front (arrow) points to +u on the sheet
    assert all(d.front_direction[0] > 0.99 for d in found)


def test_reads_one_unsure_bit_from_another_tag_are_rejected():
    """master ignores rotations: some codes are one bit from a rotation of another ID, so
    a read whose unsure cells could be that bit is refused rather than guessed."""
    from gaptrack.tags.codebook import Codebook, code_list, printed_code, to_int
    from gaptrack.tags.detect import _ambiguous

    book = Codebook.named("master")
    weights = 1 << np.arange(24, -1, -1)
    pair = None
    for tag_id, code in zip(code_list("master"), to_int(printed_code(code_list("master"))),
                            strict=True):
        for cell in range(25):
            hit = book.exact(int(code) ^ int(weights[cell]))
            if hit is not None and hit[0] != tag_id:
                pair = (int(tag_id), cell)
                break
        if pair:
            break
    tag_id, cell = pair
    bits = printed_code(tag_id).astype(bool)
    decoded = book.decode(bits.astype(np.uint8))
    assert decoded.tag_id == tag_id
    confident = np.where(bits, 1.0, -1.0)
    assert not _ambiguous(book, bits, confident, decoded)
    unsure = confident.copy()
    unsure.flat[cell] *= 0.2  # that cell read close to the threshold
    assert _ambiguous(book, bits, unsure, decoded)


@pytest.mark.parametrize("crf", [None, 18])
def test_cut_tags_on_dark_bodies_dim_blurred_and_compressed(crf):
    """Tags cut at their black border on dark insect bodies (albedo 0.05-0.2), tilted up
    to 60 degrees, dim (white at 60-110), defocused (sigma 0.5-1 px), and in H.264: every
    tag of 30 px and more is found with its ID (20 px and more without compression), and
    nothing else. Corner accuracy is checked at what the detector achieves today (issue
    18 asks for 0.1 px)."""
    from gaptrack.synth.benchset import hazard_images

    frames = hazard_images(4, [20, 24, 30, 40, 60, 100], seed=11, blur_sigma_px=(0.5, 1.0),
                           specular_fraction=0.0, crossed_fraction=0.0, supersample=2,
                           h264_fraction=0.0 if crf is None else 1.0, crf=crf or 28)
    smallest = 20 if crf is None else 30
    errors = []
    for image in frames:
        found = {d.tag_id: d for d in detect(image.image)}
        assert set(found) <= set(image.tag_ids.tolist())
        for k, tag_id in enumerate(image.tag_ids):
            if image.min_side_px[k] >= smallest:
                assert int(tag_id) in found
                errors.append(np.linalg.norm(found[int(tag_id)].corners - image.corners[k],
                                             axis=1))
    errors = np.concatenate(errors)
    # measured: RMS 0.104 px, worst 0.23 px; with H.264, 0.142 and 0.27 px
    assert np.sqrt(np.mean(errors**2)) < (0.13 if crf is None else 0.2)
    assert errors.max() < (0.35 if crf is None else 0.4)


@pytest.mark.parametrize("seed", [11, 12])
def test_tags_in_heavily_compressed_video_are_fitted_whole(seed):
    """H.264 at crf 28 smears and rings the edges of cut tags on dark bodies, so the edge
    refinement of some does not converge, or converges off: the whole-tag model fit
    still finds every tag of 40 px and more (the edge refinement alone: 27 of these 31),
    and no other ID."""
    from gaptrack.synth.benchset import hazard_images

    frames = hazard_images(4, [40, 60, 100], seed=seed, blur_sigma_px=(0.5, 1.0),
                           specular_fraction=0.0, crossed_fraction=0.0, supersample=2,
                           h264_fraction=1.0, crf=28)
    for image in frames:
        found = {d.tag_id for d in detect(image.image)}
        assert found <= set(image.tag_ids.tolist())
        assert {int(t) for k, t in enumerate(image.tag_ids)
                if image.min_side_px[k] >= 40} <= found
