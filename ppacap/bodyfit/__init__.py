"""Fitting the anny body model to a recorded flight: one body shape, one pose per frame, from what a
real flight records (depth, actor pixels, calibration, camera poses, 2D keypoints, the track).

``fit_flight`` reads a recording and fits; ``fit_body`` fits frames already read; ``posed_vertices``
poses the fitted body at a frame for viewing and scoring. The method: ``ppacap.bodyfit.fit``;
the fast posing it relies on: ``ppacap.bodyfit.skeleton``. ``canonical.fuse_canonical`` fuses
every frame's coloured points onto the fitted body into the whole-body model (per-vertex offsets
and colours), which ``canonical.write_mesh`` writes as PLY or GLB and ``canonical.four_view_figure`` draws.
"""
