"""Change masks in the folder format: found, size-checked, read, written back, counted as truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from placechange_jax.data.folder import load_folder
from placechange_jax.data.queries import select_queries
from placechange_jax.data.readers import mask_hits, mask_name
from placechange_jax.data.sequence import DatasetError, write_folder

W, H = 40, 30


def _dataset(root, n=4, split=("map", "map", "query", "query")):
    rng = np.random.default_rng(0)
    names = [f"images/f{i}.jpg" for i in range(n)]
    (root / "images").mkdir(parents=True)
    for name in names:
        assert cv2.imwrite(str(root / name), (rng.random((H, W, 3)) * 255).astype(np.uint8))
    rows = [f"{nm},{i},{i % 2},0,{split[i]}" for i, nm in enumerate(names)]
    (root / "sequence.csv").write_text("image,t,x,y,split\n" + "\n".join(rows) + "\n")
    return names


def _mask(path, m):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), m)


def test_masks_are_found_read_and_count_as_truth(tmp_path):
    names = _dataset(tmp_path)
    gray = np.zeros((H, W), np.uint8)
    gray[5:10, 20:30] = 1  # any non-zero value is a change
    _mask(tmp_path / mask_name(names[3]), gray)
    color = np.zeros((H, W, 3), np.uint8)
    color[0, 0, 2] = 200  # one channel set is enough
    _mask(tmp_path / "masks/images/f2.png", color)  # the suffix-replaced spelling
    seq = load_folder(tmp_path)
    assert seq.masks == (None, None, "masks/images/f2.png", mask_name(names[3]))
    assert seq.mask_of(0) is None
    m3 = seq.mask_of(3)
    assert m3.shape == (H, W) and m3.dtype == bool
    np.testing.assert_array_equal(m3, gray != 0)
    m2 = seq.mask_of(2)
    assert m2.sum() == 1 and m2[0, 0]
    np.testing.assert_array_equal(seq.truth_frames, [False, False, True, True])
    q = select_queries(seq, max_ref_dist_m=5.0)  # no boxes at all: masks alone qualify
    np.testing.assert_array_equal(q.frames, [2, 3])
    np.testing.assert_array_equal(q.refs, [0, 1])  # x = 0, 1 -> map frames 0 and 1


def test_no_mask_folder_means_no_masks(tmp_path):
    _dataset(tmp_path)
    seq = load_folder(tmp_path)
    assert seq.masks is None and seq.mask_of(2) is None
    assert not seq.truth_frames.any()
    with pytest.raises(DatasetError, match="none has a change box or mask"):
        select_queries(seq)


def test_mask_of_wrong_size_names_file_and_both_sizes(tmp_path):
    names = _dataset(tmp_path)
    _mask(tmp_path / mask_name(names[2]), np.zeros((H + 1, W), np.uint8))
    with pytest.raises(DatasetError, match=rf"f2.jpg.png is {W}x{H + 1} but .*is {W}x{H}"):
        load_folder(tmp_path)
    with pytest.raises(DatasetError, match="must have its image's size"):
        load_folder(tmp_path, check_images=False)


def test_stray_duplicate_and_corrupt_masks(tmp_path):
    names = _dataset(tmp_path)
    _mask(tmp_path / "masks/images/nope.png", np.zeros((H, W), np.uint8))
    with pytest.raises(DatasetError, match="nope.png: change mask of no image"):
        load_folder(tmp_path)
    (tmp_path / "masks/images/nope.png").unlink()
    _mask(tmp_path / mask_name(names[1]), np.zeros((H, W), np.uint8))
    _mask(tmp_path / "masks/images/f1.png", np.zeros((H, W), np.uint8))
    with pytest.raises(DatasetError, match="has two change masks"):
        load_folder(tmp_path)
    (tmp_path / "masks/images/f1.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="f1.png"):
        load_folder(tmp_path)


def test_write_folder_copies_masks_to_a_new_root(tmp_path):
    names = _dataset(tmp_path / "a")
    m = np.zeros((H, W), np.uint8)
    m[3:7, 4:9] = 255
    _mask(tmp_path / "a/masks/images/f3.png", m)
    seq = load_folder(tmp_path / "a")
    write_folder(seq)  # same root: nothing is duplicated
    assert load_folder(tmp_path / "a").masks == seq.masks
    dst = tmp_path / "b"
    (dst / "images").mkdir(parents=True)
    for nm in names:
        (dst / nm).write_bytes((tmp_path / "a" / nm).read_bytes())
    write_folder(seq, dst)
    back = load_folder(dst)
    assert back.masks == (None, None, None, mask_name(names[3]))
    np.testing.assert_array_equal(back.mask_of(3), m != 0)


def test_mask_hits_matches_a_plain_loop():
    rng = np.random.default_rng(1)
    mask = rng.random((H, W)) < 0.3
    xy = rng.uniform(-3, W + 3, size=(200, 2)) * [1, H / W]  # some outside the image
    xy[:5] = [[0.5, 0.5], [1.5, 2.5], [W - 0.4, H - 0.6], [-2, 3], [W + 2, H + 2]]
    want = [
        mask[min(max(int(round(y)), 0), H - 1), min(max(int(round(x)), 0), W - 1)] for x, y in xy
    ]
    np.testing.assert_array_equal(mask_hits(mask, xy), want)
    assert mask_hits(mask, np.zeros((0, 2))).shape == (0,)


def test_nuisance_masks_are_found_checked_united_with_boxes_and_copied(tmp_path):
    from placechange_jax.data.readers import nuisance_name

    names = _dataset(tmp_path)
    leaves = np.zeros((H, W), np.uint8)
    leaves[2:6, 3:9] = 255
    _mask(tmp_path / nuisance_name(names[1]), leaves)
    (tmp_path / "changes.csv").write_text(
        f"image,x0,y0,x1,y1,kind\n{names[1]},30,20,32,22,nuisance\n{names[2]},1,1,4,4,added\n"
    )
    seq = load_folder(tmp_path)
    assert seq.nuisance == (None, nuisance_name(names[1]), None, None)
    assert seq.masks is None  # nuisance masks are not change masks
    ref = leaves != 0
    ref[20:23, 30:33] = True  # the nuisance box, edges included
    np.testing.assert_array_equal(seq.nuisance_of(1), ref)
    assert seq.nuisance_of(0) is None
    np.testing.assert_array_equal(seq.truth_frames, [False, False, True, False])
    out = write_folder(seq, tmp_path / "copy")
    assert (out / nuisance_name(names[1])).read_bytes() == (
        tmp_path / nuisance_name(names[1])
    ).read_bytes()
    # a stray or mis-sized nuisance mask names the file, as a change mask does
    _mask(tmp_path / "nuisance/images/zz.jpg.png", leaves)
    with pytest.raises(DatasetError, match=r"zz\.jpg\.png: nuisance mask of no image"):
        load_folder(tmp_path)
    (tmp_path / "nuisance/images/zz.jpg.png").unlink()
    _mask(tmp_path / nuisance_name(names[0]), np.zeros((H + 1, W), np.uint8))
    with pytest.raises(DatasetError, match=rf"nuisance mask .*f0\.jpg\.png is {W}x{H + 1}"):
        load_folder(tmp_path)
