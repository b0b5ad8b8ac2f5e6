"""Pictures of frames with huge coordinates: geometry is cut at the drawing box before it reaches matplotlib.

A lane of points 1e9 or 1e38 m away kept matplotlib's dash generator busy for ever (and deaf to SIGTERM); the
clipping functions are checked here against an exact reference, and the real drawing of such frames against
the box. Geometry inside the box must reach matplotlib unchanged (the same PNG bytes as without clipping).
"""

import dataclasses
import functools
import math
import pickle
import subprocess
import sys
import warnings
from fractions import Fraction

import numpy as np
import pytest
from conftest import ROOT, examples
from hypothesis import example, given, settings
from hypothesis import strategies as st

import olv2bench
import olv2bench.plots.bev as bev
from olv2bench.config import EvalConfig
from olv2bench.constants import BEV_DRAW_MARGIN_M
from olv2bench.evaluator import pair_frames
from olv2bench.plots.bev import BEV_DRAW_BOX_M, BEV_RANGE_M, clip_polygon, clip_polyline, frame_view, inside_box

BOX = BEV_DRAW_BOX_M
X0, X1, Y0, Y1 = BOX
LS_CASE = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"  # segments, lanelines, closed and open areas
HUGE = (1e9, float(np.float32(1e38)))  # as the readers' float32 holds them
#: The sides of the box, ``(axis, bound, lower)``: the half-plane ``xy[axis] >= bound`` (lower) or ``<=``.
SIDES = ((0, X0, True), (0, X1, False), (1, Y0, True), (1, Y1, False))

coord = st.one_of(
    st.floats(-150, 150), st.floats(-150, 150), st.floats(-150, 150),  # mostly around the box
    st.sampled_from([X0, X1, Y0, Y1, 0.0]),  # on its sides
    st.sampled_from([1e5, -1e5, 1e9, -1e9, HUGE[1], -HUGE[1], 1e300, -1e300]),
    st.sampled_from([math.nan, math.inf, -math.inf]),  # the readers refuse them; the drawing drops them
)
point = st.tuples(coord, coord, st.floats(-5, 5))


def _array(points):
    return np.asarray(points, dtype=np.float64).reshape(-1, 3)


def _finite(p):
    return all(math.isfinite(c) for c in p[:2])


def _in_box(p):
    return X0 <= p[0] <= X1 and Y0 <= p[1] <= Y1


def _scale(*points):
    """Rounding tolerance of points computed from these: relative to the largest coordinate."""
    return 1e-9 * (1.0 + max(abs(c) for p in points for c in p[:2]))


def _exact_segment(p, q):
    """The part of the segment ``p -> q`` in the box, in exact rationals (Liang-Barsky): (start, end) or None."""
    px, py, qx, qy = (Fraction(c) for c in (p[0], p[1], q[0], q[1]))
    dx, dy = qx - px, qy - py
    t0, t1 = Fraction(0), Fraction(1)
    for pk, qk in ((-dx, px - Fraction(X0)), (dx, Fraction(X1) - px), (-dy, py - Fraction(Y0)), (dy, Fraction(Y1) - py)):
        if pk == 0:
            if qk < 0:
                return None
        elif pk < 0:
            t0 = max(t0, qk / pk)
        else:
            t1 = min(t1, qk / pk)
    if t0 > t1:
        return None
    return tuple(np.array([float(px + t * dx), float(py + t * dy)]) for t in (t0, t1))


def _near_segment(a, p, q, tol):
    """Whether the point ``a`` is within ``tol`` of the segment ``p -> q``, in exact rationals."""
    a, p, q = ([Fraction(c) for c in v[:2]] for v in (a, p, q))
    d, w = (q[0] - p[0], q[1] - p[1]), (a[0] - p[0], a[1] - p[1])
    dd = d[0] ** 2 + d[1] ** 2
    t = min(Fraction(1), max(Fraction(0), (w[0] * d[0] + w[1] * d[1]) / dd)) if dd else Fraction(0)
    return (w[0] - t * d[0]) ** 2 + (w[1] - t * d[1]) ** 2 <= Fraction(tol) ** 2


def _drawn_segments(out):
    """The segments a clipped polyline draws (consecutive rows without a NaN row between them)."""
    gap = np.isnan(out).any(axis=1)
    assert not gap[:1].any() and not gap[-1:].any() and not (gap[1:] & gap[:-1]).any()  # NaN rows only between pieces
    assert np.isnan(out[gap]).all()
    segments = []
    for piece in np.split(out, np.nonzero(gap)[0]) if len(out) else []:
        piece = piece[~np.isnan(piece).any(axis=1)]
        assert len(piece) >= 2  # every piece is a line
        segments += [(piece[i], piece[i + 1]) for i in range(len(piece) - 1)]
    return segments


def _inside_points_kept(xyz, out, keep):
    """Every point of ``keep`` appears exactly in ``out``, in order."""
    rows = iter(out[~np.isnan(out).any(axis=1)])
    for p in xyz[keep]:
        assert any(np.array_equal(r, p[:2]) for r in rows), p


def _on_box_or_input(out, xyz):
    """Every point of ``out`` is in the box, and is an input point or lies on a side of the box."""
    pts = out[~np.isnan(out).any(axis=1)]
    assert inside_box(pts).all()
    for r in pts:
        assert r[0] in (X0, X1) or r[1] in (Y0, Y1) or any(np.array_equal(r, p[:2]) for p in xyz), r


@settings(max_examples=examples(300), deadline=None)
@given(st.lists(point, max_size=10))
@example([(0.0, 0.0, 0.0), (0.0, HUGE[1], 0.0), (0.0, 31.0, 0.0), (0.0, 0.0, 0.0)])  # out and back: two pieces
@example([(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (-1e9, 30.0, 0.0), (1e300, 55.0, 0.0)])  # misses the box by 1e-290
@example([(0.0, 0.0, 0.0), (0.0, 30.0, 0.0), (HUGE[1], 31.0, 0.0)])  # along a side, within 1e-36 of it
def test_polylines_are_cut_at_the_box_as_an_exact_clip_would(points):
    xyz = _array(points)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow or invalid-value warnings either
        out = clip_polyline(xyz)
    assert out.dtype == np.float64 and out.shape[1:] == (2,)
    if all(_finite(p) and _in_box(p) for p in points):  # inside: the very values, nothing re-sampled
        assert np.array_equal(out, xyz[:, :2])
        return
    _on_box_or_input(out, xyz)
    finite = np.array([_finite(p) for p in points], dtype=bool)
    neighbour = np.zeros_like(finite)  # a point is drawn with a segment: it needs a finite neighbour
    neighbour[1:] |= finite[:-1]
    neighbour[:-1] |= finite[1:]
    _inside_points_kept(xyz, out, inside_box(xyz) & neighbour)

    # Against the exact reference: the drawn segments are, in order, the clipped pieces of the input's segments;
    # rounding may keep or drop a degenerate piece (shorter than the rounding of its coordinates).
    drawn = _drawn_segments(out)
    refs = []
    for p, q in zip(points[:-1], points[1:]):
        ok = _finite(p) and _finite(q)
        # Rounding: a crossing is measured from the end inside (when one is), so it is precise however far
        # the other end; from two far ends it is relative to their size.
        near = [v for v in (p, q) if ok and _in_box(v)]
        ref, tol = (_exact_segment(p, q), _scale(*near, BOX[::2], BOX[1::2]) if near else _scale(p, q)) if ok else (None, 0.0)
        refs.append((p, q, ref, tol, ref is None or np.linalg.norm(ref[1] - ref[0]) <= tol))
    assert _aligned(drawn, refs), (drawn, refs)


def _matches(drawn, ref):
    """Whether a drawn segment is the clipped piece ``ref`` of one input segment, up to rounding: it lies on the
    segment (and in the box, checked elsewhere) and covers the exact piece, both within the rounding, and goes
    the segment's way. (Along a segment that runs within rounding of a side of the box, the drawn piece may
    be longer than the exact one.)"""
    (a, b), (p, q, exact, tol, _) = drawn, ref
    if tol == 0.0:  # a segment with a non-finite end is never drawn
        return False
    if not (_near_segment(a, p, q, tol) and _near_segment(b, p, q, tol)):
        return False
    if exact is not None and not (_near_segment(exact[0], a, b, tol) and _near_segment(exact[1], a, b, tol)):
        return False
    return bool(np.linalg.norm(b - a) <= 2 * tol or np.dot(b - a, 0.5 * np.subtract(q[:2], p[:2])) > 0)


def _aligned(drawn, refs):
    """Whether ``drawn`` matches the input's segments in order, every unmatched segment degenerate."""

    @functools.lru_cache(maxsize=None)
    def rest(j, k):
        if k == len(refs):
            return j == len(drawn)
        if j < len(drawn) and _matches(drawn[j], refs[k]) and rest(j + 1, k + 1):
            return True
        return refs[k][4] and rest(j, k + 1)

    return rest(0, 0)


def _exact_polygon(points):
    """Sutherland-Hodgman in exact rationals: the ring clipped to the box (open, possibly degenerate)."""
    ring = [(Fraction(p[0]), Fraction(p[1])) for p in points if _finite(p)]
    if len(ring) > 1 and ring[0] == ring[-1]:
        ring.pop()
    for axis, bound, lower in SIDES:
        inside = (lambda v: v[axis] >= bound) if lower else (lambda v: v[axis] <= bound)  # noqa: B023
        out = []
        for i, c in enumerate(ring):
            n = ring[(i + 1) % len(ring)]
            if inside(c) != inside(n):
                t = (Fraction(bound) - c[axis]) / (n[axis] - c[axis])
                out.append((c[0] + t * (n[0] - c[0]), c[1] + t * (n[1] - c[1])))
            if inside(n):
                out.append(n)
        ring = out
    return ring


def _area(ring):
    """Signed area (shoelace) of a ring of rationals or floats, exactly."""
    v = [(Fraction(x), Fraction(y)) for x, y in ring]
    return sum(v[i][0] * v[(i + 1) % len(v)][1] - v[(i + 1) % len(v)][0] * v[i][1] for i in range(len(v))) / 2


@settings(max_examples=examples(300), deadline=None)
@given(st.lists(point, min_size=1, max_size=10), st.booleans())
def test_polygons_are_clipped_to_the_box_as_an_exact_clip_would(points, closed):
    if closed:
        points = points + points[:1]
    xyz = _array(points)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = clip_polygon(xyz)
    assert out.dtype == np.float64 and out.shape[1:] == (2,)
    if all(_finite(p) and _in_box(p) for p in points):
        assert np.array_equal(out, xyz[:, :2])
        return
    assert not np.isnan(out).any()
    if len(out):
        assert len(out) >= 4 and np.array_equal(out[0], out[-1])  # a closed ring, a fill stays a fill
        _on_box_or_input(out, xyz)
        ring = xyz[:-1] if closed else xyz  # the ring's points, each once; the clipped ring may start elsewhere
        _inside_points_kept(ring, np.concatenate([out[:-1], out[:-1]]), inside_box(ring))
    exact = _exact_polygon(points)
    got = _area(out[:-1]) if len(out) else 0
    tol = _scale(*(p for p in points if _finite(p))) * 2 * math.hypot(X1 - X0, Y1 - Y0) * (len(points) + 4) \
        if any(_finite(p) for p in points) else 0.0
    assert abs(float(got - (_area(exact) if len(exact) >= 3 else 0))) <= tol


def test_clipping_examples():
    # A lane from far behind into the view keeps the part from the box's side on, in its direction.
    out = clip_polyline(np.array([[-1e38, 0.0, 0.0], [0.0, 0.0, 0.0], [10.0, 5.0, 0.0]]))
    assert np.array_equal(out, [[X0, 0.0], [0.0, 0.0], [10.0, 5.0]])
    # The crossing is measured from the end inside: precise however far the other end.
    for far in (1e9, HUGE[1], 1e300):
        out = clip_polyline(np.array([[1.0, 2.0], [far, 0.5 * far]]))
        assert np.array_equal(out[0], [1.0, 2.0]) and out[1, 0] == X1 and out[1, 1] == pytest.approx(2 + 0.5 * (X1 - 1))
    # Out and back in: two pieces, a NaN row between them.
    out = clip_polyline(np.array([[0.0, 0.0], [1e9, 0.0], [0.0, 1.0]]))
    assert np.array_equal(out[:2], [[0.0, 0.0], [X1, 0.0]]) and np.isnan(out[2]).all()
    assert out[3, 0] == X1 and np.array_equal(out[4], [0.0, 1.0]) and len(out) == 5
    assert clip_polyline(np.full((4, 3), 1e38)).shape == (0, 2)  # wholly outside: nothing
    # Lines through the box between two far points: where they cross it is rounded, but inside it.
    rng = np.random.default_rng(0)
    for far in (1e9, HUGE[1], 1e300):
        through = rng.uniform((X0, Y0), (X1, Y1), (500, 2))
        d = rng.normal(size=(500, 2))
        xy = np.stack([through - far * d, through + far * d], axis=1).reshape(-1, 2)
        out = clip_polyline(xy)
        assert inside_box(out[~np.isnan(out).any(axis=1)]).all() and len(out) > 500
    assert clip_polyline(np.array([[0.0, 0.0], [math.nan, 0.0], [1.0, 1.0]])).shape == (0, 2)
    # A filled square around the whole box becomes the box.
    ring = clip_polygon(np.array([[-1e38, -1e38], [1e38, -1e38], [1e38, 1e38], [-1e38, 1e38], [-1e38, -1e38]]))
    assert float(_area(ring[:-1])) == (X1 - X0) * (Y1 - Y0) and np.array_equal(ring[0], ring[-1])
    assert clip_polygon(np.array([[1e9, 1e9], [2e9, 1e9], [1e9, 2e9], [1e9, 1e9]])).shape == (0, 2)
    assert BOX == (BEV_RANGE_M[0] - BEV_DRAW_MARGIN_M, BEV_RANGE_M[1] + BEV_DRAW_MARGIN_M,
                   BEV_RANGE_M[2] - BEV_DRAW_MARGIN_M, BEV_RANGE_M[3] + BEV_DRAW_MARGIN_M)
    assert BEV_DRAW_MARGIN_M > 2.0  # beyond the axes' limits


# -- drawing ---------------------------------------------------------------------------------------------------


def _views(case_dir, frames):
    pairs = list(pair_frames(olv2bench.open_ground_truth(str(case_dir / "gt.pkl")),
                             olv2bench.open_predictions(str(case_dir / "pred.pkl"))))
    return [frame_view(*pairs[i], EvalConfig(), 1.0) for i in frames]


def _blow_up_lines(lines, value, rings=False):
    """Copies of ``lines`` with points moved ``value`` metres away: all of them, the last, the first, a middle one
    (and for closed rings only the middle ones, so that they stay closed), every fifth line left alone."""
    out = []
    for i, xyz in enumerate(lines):
        xyz = np.array(xyz, dtype=np.float64)
        n, k = len(xyz), i % 5
        if rings and n >= 3 and np.array_equal(xyz[0], xyz[-1]):
            if k in (0, 1):
                xyz[1:-1, :2] = (value, -value) if k == 0 else (-value, value)  # all but the closing point
            elif k in (2, 3):
                xyz[n // 2, :2] = value  # one vertex
        elif k == 0:
            xyz[:, :2] = value
        elif k == 1:
            xyz[-1, :2] = (value, -value)
        elif k == 2:
            xyz[0, :2] = (-value, 0.5 * value)
        elif k == 3 and n >= 3:
            xyz[n // 2, :2] = (value, value)
        out.append(xyz)
    return tuple(out)


def _blown_up(view, value):
    """``view`` with huge lanes, lanelines and areas, edges between its lanes and labels on every lane."""
    gt_lanes, pred_lanes = _blow_up_lines(view.gt_lanes, value), _blow_up_lines(view.pred_lanes, value)
    edges = list(view.edges)
    for side, lanes in (("gt", gt_lanes), ("pred", pred_lanes)):
        edges += [("missed" if side == "gt" else "spurious", side, i, (i + 1) % len(lanes)) for i in range(len(lanes))]
    seg = view.segments
    if seg is not None:
        seg = dataclasses.replace(seg, gt_lanelines=_blow_up_lines(seg.gt_lanelines, value),
                                  pred_lanelines=_blow_up_lines(seg.pred_lanelines, value),
                                  gt_areas=_blow_up_lines(seg.gt_areas, value, rings=True),
                                  pred_areas=_blow_up_lines(seg.pred_areas, value, rings=True))
    boxes = {}
    for side in ("gt_boxes", "pred_boxes"):  # traffic elements: wholly far away, and reaching far away
        bx = np.array(getattr(view, side), dtype=np.float64)
        if len(bx):
            bx[0] = [[value, value], [value + 1.0, value + 1.0]]
        if len(bx) > 1:
            bx[1, 1] = [value, value]
        boxes[side] = bx
    return dataclasses.replace(view, gt_lanes=gt_lanes, pred_lanes=pred_lanes, edges=tuple(edges), segments=seg,
                               gt_lcte=tuple((i, 0) for i in range(len(gt_lanes))),
                               pred_lcte=tuple((i, 0) for i in range(len(pred_lanes))), **boxes)


def _plotted_points(ax):
    """Every data point the BEV axes draw (plot coordinates: y, x), with what drew it."""
    for line in ax.lines:
        yield line, line.get_xydata()
    for patch in ax.patches:
        yield patch, patch.get_patch_transform().transform(patch.get_path().vertices)
    for text in ax.texts:  # labels and annotations (arrowheads, edges)
        yield text, np.array([text.get_position()] + ([text.xy] if hasattr(text, "xy") else []), dtype=np.float64)
    for coll in ax.collections:
        yield coll, np.asarray(coll.get_offsets(), dtype=np.float64)


#: The views drawn with huge coordinates: segments with lanelines and labels; segments with closed and open
#: areas; centerlines with many edges and labels.
EXTREME_VIEWS = [(LS_CASE, 0), (LS_CASE, 2), (ROOT / "fixtures" / "conformance" / "public-mixed-a", 3)]


@pytest.mark.parametrize("value", HUGE)
@pytest.mark.parametrize("case_dir,frame", EXTREME_VIEWS)
def test_huge_coordinates_draw_within_the_box(tmp_path, case_dir, frame, value):
    pytest.importorskip("matplotlib")
    plt = bev.require_matplotlib()
    view = _blown_up(_views(case_dir, [frame])[0], value)
    fig = bev.draw_frame(view)
    try:
        ax = fig.axes[0]
        drawn = 0
        for artist, yx in _plotted_points(ax):
            yx = yx[~np.isnan(yx).any(axis=1)]
            assert inside_box(yx[:, ::-1]).all(), (artist, yx)
            drawn += len(yx)
        assert drawn > 10 and ax.lines  # what lies in the view is still drawn
        if len(view.pred_lanes) >= 5:  # every fifth lane is left alone: its arrowhead and label
            assert ax.texts
        if view.segments is not None and view.segments.gt_areas:
            assert len(ax.patches) > 1  # the clipped rings are still polygons (besides the range's frame)
        front = fig.axes[1]  # traffic-element boxes and labels: within the image and its margin
        (w, h), m = bev.FRONT_IMAGE_PX, bev._FRONT_DRAW_MARGIN_PX
        for artist, uv in _plotted_points(front):
            assert ((uv >= -m) & (uv <= np.array([w, h]) + m)).all(), (artist, uv)
        if len(view.pred_boxes) > 1:
            assert len(front.patches) >= len(view.pred_boxes)  # image frame + all but the far box of each side
    finally:
        plt.close(fig)


def test_huge_views_render_and_the_plot_command_finishes(tmp_path):
    """Rendering used never to end (nor to honour SIGTERM): every view above rendered to PNG, then the plot command
    on a prediction of huge segments, all in one child process, killed if it hangs."""
    pytest.importorskip("matplotlib")
    views = [_blown_up(_views(case_dir, [frame])[0], value) for case_dir, frame in EXTREME_VIEWS for value in HUGE]
    with open(tmp_path / "views.pkl", "wb") as fh:
        pickle.dump(views, fh)
    with open(LS_CASE / "pred.pkl", "rb") as fh:  # a fixture of this repository
        pred = pickle.load(fh)
    token = ("val", "00011000", "315970000000000000")
    segments = pred["results"][token]["predictions"]["lane_segment"]
    for seg, value in zip(segments, HUGE * 2):
        for key in ("centerline", "left_laneline", "right_laneline"):
            seg[key] = np.array(seg[key], dtype=np.float32)
        seg["centerline"][:] = np.float32(value)
        seg["left_laneline"][-1] = np.float32(-value)
    with open(tmp_path / "pred.pkl", "wb") as fh:
        pickle.dump(pred, fh)
    code = ("import os, pickle, sys\nfrom olv2bench.cli import main\nfrom olv2bench.plots.bev import save_frame_png\n"
            "for i, view in enumerate(pickle.load(open(sys.argv[1], 'rb'))):\n"
            "    save_frame_png(view, os.path.join(sys.argv[2], f'view{i}.png'))\n"
            "sys.exit(main(sys.argv[3:]))\n")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "views.pkl"), str(tmp_path), "plot",
                          str(tmp_path / "pred.pkl"), str(LS_CASE / "gt.pkl"), "--frame", "/".join(token), "--out",
                          str(tmp_path / "pics")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    pngs = [tmp_path / f"view{i}.png" for i in range(len(views))] + [tmp_path / "pics" / bev.picture_name(token)]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def _unclipped(monkeypatch):
    """Drawing as before the drawing box: every point taken as inside, nothing clipped."""
    monkeypatch.setattr(bev, "inside_box", lambda xy, box=BOX: np.ones(len(xy), dtype=bool))
    monkeypatch.setattr(bev, "clip_polyline", lambda xyz, box=BOX: np.asarray(xyz, dtype=np.float64)[:, :2])
    monkeypatch.setattr(bev, "clip_polygon", lambda xyz, box=BOX: np.asarray(xyz, dtype=np.float64)[:, :2])
    monkeypatch.setattr(bev, "_front_rect", lambda box: tuple(float(c) for c in np.asarray(box).reshape(-1)))
    monkeypatch.setattr(bev, "_in_front", lambda u, v: True)


@pytest.mark.parametrize("case_dir,frames", [(LS_CASE, (0, 2)),
                                             (ROOT / "fixtures" / "conformance" / "public-mixed-a", (0,))])
def test_frames_inside_the_box_are_drawn_as_without_it(tmp_path, monkeypatch, case_dir, frames):
    pytest.importorskip("matplotlib")
    for i, view in zip(frames, _views(case_dir, frames)):
        lines = list(view.gt_lanes) + list(view.pred_lanes)
        if view.segments is not None:
            s = view.segments
            lines += list(s.gt_lanelines) + list(s.pred_lanelines) + list(s.gt_areas) + list(s.pred_areas)
        assert all(inside_box(xyz).all() for xyz in lines)  # the fixture frame lies in the box
        bev.save_frame_png(view, str(tmp_path / f"{i}.png"))
        with monkeypatch.context() as mp:
            _unclipped(mp)
            bev.save_frame_png(view, str(tmp_path / f"{i}-unclipped.png"))
        assert (tmp_path / f"{i}.png").read_bytes() == (tmp_path / f"{i}-unclipped.png").read_bytes()

