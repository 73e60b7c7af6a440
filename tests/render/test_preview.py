"""Headless preview renderer: exact coverage, depth order, GIF/PNG outputs."""

import numpy as np
import pytest
from PIL import Image

from amm_lightning.render import (Camera, PreviewError, contact_sheet, rasterize,
                                  render_comparison, render_frames, render_mesh, write_preview)


def _pixel_camera(size=8):
    # identity view, 1 px per unit, origin at the image centre: pixel x = 4 + x, y = 4 - y
    return Camera(np.eye(3), np.zeros(3), 1.0, size, size)


def test_known_triangle_covers_expected_pixels():
    cam = _pixel_camera()
    # pixel-space corners (0, 0), (8, 0), (0, 8): covers the centres with i + j <= 7
    tri = np.array([[-4.0, 4.0, 0.0], [4.0, 4.0, 0.0], [-4.0, -4.0, 0.0]])
    img = render_mesh(tri, np.array([[0, 1, 2]]), cam)
    covered = (img != 255).any(axis=2)
    i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="xy")  # i = column, j = row
    np.testing.assert_array_equal(covered, i + j <= 7)
    # the face looks straight at the camera; flat shading gives one colour
    assert len(np.unique(img[covered].reshape(-1, 3), axis=0)) == 1


def test_nearer_triangle_wins_in_either_order():
    big = np.array([[0, 0, 0.0], [8, 0, 0.0], [0, 8, 0.0]])
    small = np.array([[0, 0, 1.0], [4, 0, 1.0], [0, 4, 1.0]])  # nearer (larger depth)
    for order in ([big, small], [small, big]):
        face_id, depth = rasterize(np.stack(order), 8, 8)
        small_id = 1 if order[1] is small else 0
        i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="xy")
        np.testing.assert_array_equal(face_id == small_id, i + j <= 3)
        np.testing.assert_array_equal(face_id == 1 - small_id, (i + j <= 7) & (i + j > 3))
        assert depth[0, 0] == pytest.approx(1.0) and depth[7, 0] == pytest.approx(0.0)


def test_gif_frame_count_and_contact_sheet(tmp_path):
    tri = np.array([[[-3, -3, 0], [3, -3, 0], [0, 3, 0.0]]])
    frames3d = np.concatenate([tri + [0.5 * t, 0, 0] for t in range(5)])  # (5, 3, 3) moving
    frames = render_frames(frames3d, np.array([[0, 1, 2]]), size=32)
    assert frames.shape == (5, 32, 32, 3) and frames.dtype == np.uint8
    assert not np.array_equal(frames[0], frames[4])  # one camera for all frames: it moves
    gif, sheet = write_preview(tmp_path / "p.gif", frames, fps=10)
    with Image.open(gif) as im:
        assert im.n_frames == 5
        assert im.size == (32, 32)
        assert im.info["duration"] == 100
    with Image.open(sheet) as im:
        assert im.size == (4 * 32, 2 * 32)
    assert contact_sheet(frames, max_frames=3, columns=3).shape == (32, 96, 3)
    with pytest.raises(PreviewError, match="gif or .mp4"):
        write_preview(tmp_path / "p.avi", frames)


def test_side_by_side_comparison_shares_one_camera():
    tri = np.array([[[-1, -1, 0], [1, -1, 0], [0, 1, 0.0]]]).repeat(3, 0)
    moved = tri + [2.0, 0, 0]
    out = render_comparison([("ground truth", tri), ("generated", moved)], [[0, 1, 2]], size=40)
    assert out.shape == (3, 40, 80, 3)
    # shared camera: the moved triangle sits further right in its own panel
    left = np.nonzero((out[0, 20:, :40] != 255).any(axis=(0, 2)))[0]
    right = np.nonzero((out[0, 20:, 40:] != 255).any(axis=(0, 2)))[0]
    assert right.mean() > left.mean() + 5


def test_mp4_without_encoder_is_a_clear_error(tmp_path):
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        frames = np.zeros((2, 8, 8, 3), np.uint8)
        with pytest.raises(PreviewError, match="imageio-ffmpeg"):
            write_preview(tmp_path / "p.mp4", frames)
    else:
        frames = np.zeros((2, 8, 8, 3), np.uint8)
        (mp4, _) = write_preview(tmp_path / "p.mp4", frames)
        assert mp4.stat().st_size > 0


def test_video_tensor_layout_for_loggers():
    from amm_lightning.render import video_tensor

    frames = np.random.default_rng(0).integers(0, 255, (4, 6, 5, 3), dtype=np.uint8)
    v = video_tensor(frames)
    assert tuple(v.shape) == (1, 4, 3, 6, 5)
    assert int(v[0, 2, 1, 3, 4]) == int(frames[2, 3, 4, 1])
