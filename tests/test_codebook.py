"""The BEEtag codebook reproduces the original MATLAB code lists exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaptrack.errors import ConfigError
from gaptrack.tags.codebook import (
    Codebook,
    code_list,
    encode,
    passes_check,
    printed_code,
    rotations,
    tag_image,
)


def test_test_vector_2615():
    rows = ["00010", "10001", "10111", "10010", "01001"]
    expected = np.array([[int(c) for c in r] for r in rows])
    np.testing.assert_array_equal(encode(2615), expected)


def test_list_sizes():
    assert len(code_list("master")) == 8148
    assert len(code_list("rotation-safe")) == 7515
    assert len(code_list("robust")) == 110


@pytest.mark.parametrize(("name", "filename"), [("master", "masterCodeList.mat"),
                                                 ("robust", "robustCodeList.mat")])
def test_lists_equal_original_mat_files(real_data, name, filename):
    from scipy.io import loadmat

    grand = loadmat(real_data / "beetag" / filename)["grand"].ravel().astype(np.int64)
    np.testing.assert_array_equal(code_list(name), grand)


def test_every_listed_code_reads_in_exactly_one_rotation():
    for name in ("master", "rotation-safe", "robust"):
        ids = code_list(name)
        ok = passes_check(rotations(encode(ids)))
        assert ok[:, 0].all()
        assert (ok.sum(axis=1) == 1).all()


def test_distances_of_named_lists():
    master = Codebook.named("master")
    safe = Codebook.named("rotation-safe")
    robust = Codebook.named("robust")
    assert (safe.id_distance, robust.id_distance) == (3, 7)
    assert master.max_correctable == 0
    assert safe.max_correctable == 1
    assert robust.max_correctable == 2


def test_tag_image_layout():
    img = tag_image(2615, margin_cells=1)
    assert img.shape == (11, 11)
    assert img[0].all() and img[:, 0].all()  # white margin
    assert not img[1, 1:10].any() and not img[1:10, 1].any()  # black ring
    assert img[2, 2:9].all() and img[2:9, 2].all()  # white ring
    np.testing.assert_array_equal(img[3:8, 3:8], encode(2615).T)
    # front (right-hand) column of the code is the reversed check row of M
    np.testing.assert_array_equal(img[3:8, 7], encode(2615)[4])


@given(st.lists(st.tuples(st.sampled_from(list(code_list("master")[::11])),
                         st.integers(0, 3)), min_size=1, max_size=8))
def test_read_codes_are_the_printed_codes_as_read(reads):
    book = Codebook.named("master")
    ids, turns = zip(*reads, strict=True)
    codes = book.read_codes(ids, turns)
    assert codes.shape == (len(reads), 5, 5)
    for code, tag_id, k in zip(codes, ids, turns, strict=True):
        assert (code == np.rot90(printed_code(tag_id), k)).all()
        decoded = book.decode(code.astype(np.uint8))
        assert (decoded.tag_id, decoded.rotation, decoded.hamming) == (tag_id, k, 0)
    with pytest.raises(ConfigError, match="not in code list"):
        Codebook([ids[0]]).read_codes([ids[0], ids[0] + 1], [0, 0])


@settings(deadline=None)  # the first example builds the 7515-ID codebook (0.8 s)
@given(st.sampled_from(list(code_list("rotation-safe")[::37])), st.integers(0, 3),
       st.integers(0, 24))
def test_decode_any_rotation_with_one_bit_error(tag_id, k, flip):
    book = Codebook.named("rotation-safe")
    seen = np.rot90(printed_code(tag_id), k).copy()
    clean = book.decode(seen)
    assert (clean.tag_id, clean.rotation, clean.hamming) == (tag_id, k, 0)
    seen.flat[flip] ^= 1
    noisy = book.decode(seen)
    # one error is corrected to the right ID and rotation, or rejected as a tie: never wrong
    assert noisy.tag_id in (tag_id, -1)
    if noisy.valid:
        assert (noisy.rotation, noisy.hamming) == (k, 1)


def test_master_never_corrects():
    book = Codebook.named("master")
    seen = printed_code(2615).copy()
    seen[0, 0] ^= 1
    result = book.decode(seen)
    assert not result.valid or result.hamming == 0


def test_robust_corrects_two_bits():
    book = Codebook.named("robust")
    tag_id = int(code_list("robust")[5])
    seen = np.rot90(printed_code(tag_id), 3).copy()
    seen[0, 0] ^= 1
    seen[4, 3] ^= 1
    result = book.decode(seen)
    assert (result.tag_id, result.rotation, result.hamming) == (tag_id, 3, 2)


def test_custom_list_and_errors():
    book = Codebook([2615, 1041], name="lab")
    assert book.decode(printed_code(1041)).tag_id == 1041
    assert book.max_correctable >= 1
    with pytest.raises(ConfigError, match="not valid BEEtags"):
        Codebook([0, 5])
    with pytest.raises(ConfigError, match="unknown code list"):
        code_list("nope")
    with pytest.raises(ConfigError):
        book.decode_many(np.zeros((2, 4, 4)))
