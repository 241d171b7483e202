"""The renderer's tracer takes short cuts that must not change a single bit: the in-plane distance,
pooling the slow rays of many shapes, and tracing a build's grid nodes only when a take needs them."""

from __future__ import annotations

import numpy as np

from tipsense.sim.kinematics import draw_build
from tipsense.sim.renderer import (CameraRenderer, Look, ViewGrid, _camera_rays, _Centreline, _distance,
                                   _distance_plane, _focal, _trace_shapes, _view_grid, grid_nodes,
                                   in_plane_strains, trace_fields, view_from_strains, view_grid)
from tipsense.sim.shape import rest_strains, solve_statics

BUILD = draw_build(np.random.default_rng(11), "T")


def test_in_plane_distance_is_the_general_one_bit_for_bit():
    rng = np.random.default_rng(0)
    q = [rng.uniform(-30, 30, 20000), rng.uniform(-15, 15, 20000), rng.uniform(-5, 110, 20000)]
    for th_out, th_in in ((0.5, 0.2), (-0.5, 1.2), (0.0, 0.7), (0.9, 0.0), (0.0, 0.0)):
        cl = _Centreline(in_plane_strains(th_out, th_in, BUILD), BUILD)
        assert cl.planar
        assert _distance_plane(cl.trace_segs, *q).tobytes() == _distance(cl.trace_segs, *q).tobytes()
    loaded = solve_statics(rest_strains([40.0], BUILD), np.array([[0.0, 2.0, 0.0]]), BUILD)[0]
    assert not _Centreline(loaded, BUILD).planar  # bent out of the plane: the general distance


def test_pooled_tracing_gives_each_shape_what_tracing_it_alone_gives():
    px, py = np.meshgrid(np.linspace(-200, 200, 41), np.linspace(-150, 150, 31))
    rays = _camera_rays(px, py, _focal(480), BUILD)
    loaded = solve_statics(rest_strains([10.0, 50.0], BUILD), np.array([[1.5, 0, 0], [-1.0, 1.5, 0]]), BUILD)
    shapes = [in_plane_strains(0.3, 0.1, BUILD), *loaded, in_plane_strains(0.0, 0.6, BUILD),
              in_plane_strains(-0.4, 0.9, BUILD)]
    together = list(_trace_shapes(shapes, BUILD, rays))
    for k, shape in enumerate(shapes):
        assert together[k].tobytes() == trace_fields(shape, BUILD, rays).tobytes()


def test_grid_nodes_are_traced_when_needed_and_come_out_as_a_full_trace_does():
    size = (96, 72)
    lazy, full = ViewGrid(BUILD, *size), ViewGrid(BUILD, *size)
    full.need(np.argwhere(~full.traced))
    for node in ((4, 4), (4, 5), (0, 10), (4, 4)):
        lazy.need([node])
    assert lazy.traced.sum() == 3
    for i, j in np.argwhere(lazy.traced):
        assert lazy.fields[i, j].tobytes() == full.fields[i, j].tobytes()


def test_frames_are_the_same_whether_nodes_are_traced_up_front_on_demand_or_all_at_once():
    views = view_from_strains(solve_statics(rest_strains([15.0, 35.0, 60.0], BUILD),
                                            np.array([[0, 0, 0], [1.0, 0.5, 0], [-1.5, 0, 0]]), BUILD), BUILD)
    needed = {ij for v in views for _, ij in grid_nodes(v[0], v[1])}
    frames = {}
    for how in ("told", "on demand", "whole grid"):
        _view_grid.cache_clear()  # a fresh grid for the build each time
        if how == "whole grid":
            view_grid(BUILD, 96, 72)
        ren = CameraRenderer(BUILD, "cam0", (96, 72), Look(), seed=3, views=views if how == "told" else None)
        if how == "told":
            assert {tuple(ij) for ij in np.argwhere(ren._grid.traced)} == needed
        frames[how] = [ren.render(v, 30.0).tobytes() for v in views]
        if how != "whole grid":
            assert {tuple(ij) for ij in np.argwhere(ren._grid.traced)} == needed  # no other node traced
    assert frames["told"] == frames["on demand"] == frames["whole grid"]
