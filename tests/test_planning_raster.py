"""planning_eval.synthetic.rasterize (one masked byte write per run of occupied cells in a row) against a
plain reference (a per-window inside test, bits set with ``np.bitwise_or.at``): the packed grids must be
byte-identical."""
import numpy as np

from planning_eval.collision import _START, GRID, RESOLUTION
from planning_eval.synthetic import generate_frames, rasterize


def rasterize_reference(frames, rows):
    """Reference rasteriser: each box tested on a window of cells, bits set one by one with ``np.bitwise_or.at``."""
    rows = np.asarray(rows)
    f = rows.size
    packed = np.zeros((2, f, 7, GRID, GRID // 8), np.uint8)
    boxes, valid, gcls = frames.boxes[rows], frames.valid[rows], frames.grid_class[rows]
    fi, si, mi = np.nonzero(valid & (gcls[:, None, :] > 0))
    b = boxes[fi, si, mi].astype(np.float64)
    g = gcls[fi, mi]
    cs, sn = np.abs(np.cos(b[:, 4])), np.abs(np.sin(b[:, 4]))
    sizes = np.array([3, 5, 7, 9, 13, 17, 25, 35, 51, 75])
    need_r = 2 * np.ceil((b[:, 2] * sn + b[:, 3] * cs) / 2 / RESOLUTION).astype(int) + 3
    need_c = 2 * np.ceil((b[:, 2] * cs + b[:, 3] * sn) / 2 / RESOLUTION).astype(int) + 3
    key = np.searchsorted(sizes, need_r) * len(sizes) + np.searchsorted(sizes, need_c)
    for kk in np.unique(key):
        sel = key == kk
        kr, kc = sizes[kk // len(sizes)], sizes[kk % len(sizes)]
        bb = b[sel]
        rc = np.rint((bb[:, 1] - _START) / RESOLUTION).astype(int)
        cc = np.rint((-bb[:, 0] - _START) / RESOLUTION).astype(int)
        rr = rc[:, None, None] + (np.arange(kr) - kr // 2)[None, :, None]
        cl = cc[:, None, None] + (np.arange(kc) - kc // 2)[None, None, :]
        py = rr * RESOLUTION + _START - bb[:, 1, None, None]
        px = -(cl * RESOLUTION + _START) - bb[:, 0, None, None]
        c4, s4 = np.cos(bb[:, 4])[:, None, None], np.sin(bb[:, 4])[:, None, None]
        inside = ((np.abs(px * c4 + py * s4) <= bb[:, 2, None, None] / 2)
                  & (np.abs(-px * s4 + py * c4) <= bb[:, 3, None, None] / 2))
        inside &= (rr >= 0) & (rr < GRID) & (cl >= 0) & (cl < GRID)
        j, a, e = np.nonzero(inside)
        r_i, c_i = rr[j, a, 0], cl[j, 0, e]
        f_i, s_i = fi[sel][j], si[sel][j]
        bits = (np.uint8(128) >> (c_i & 7).astype(np.uint8)).astype(np.uint8)
        is_veh = g[sel][j] == 1
        np.bitwise_or.at(packed[1], (f_i, s_i, r_i, c_i >> 3), bits)
        np.bitwise_or.at(packed[0], (f_i[is_veh], s_i[is_veh], r_i[is_veh], c_i[is_veh] >> 3), bits[is_veh])
    return packed[0], packed[1]


def test_raster_byte_identical_to_reference():
    frames = generate_frames(300, seed=21)
    # boxes near and beyond the grid edge, and at exact right angles, exercise the clipping paths
    frames.boxes[:20, :, :4, 1] += np.linspace(-60, 60, 20)[:, None, None]
    frames.boxes[20:40, :, 4:8, 0] += np.linspace(-55, 55, 20)[:, None, None]
    frames.boxes[40:60, :, :, 4] = np.pi / 2
    rows = np.r_[np.arange(0, 300, 2), np.arange(1, 300, 2)]  # a permuted, multi-block selection
    got, want = rasterize(frames, rows), rasterize_reference(frames, rows)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype == np.uint8 and g.shape == w.shape == (300, 7, 200, 25)
        assert g.tobytes() == w.tobytes()
    assert want[0].any() and (np.unpackbits(want[1]).sum() > np.unpackbits(want[0]).sum())
    veh, vp = rasterize(frames, [])
    assert veh.shape == vp.shape == (0, 7, 200, 25)
