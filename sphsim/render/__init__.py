"""Rendering: SPH-interpolated images, movies and diagnostics plots.

* :mod:`sphsim.render.interpolate` -- column-density projection through the kernel (SPLASH,
  Price 2007), density-weighted projections, kernel-interpolated slices (Numba, parallel,
  deterministic);
* :mod:`sphsim.render.particles`   -- the seed's look: depth-ordered discs, red to yellow;
* :mod:`sphsim.render.camera`      -- centre (fixed/densest/com/sink), width, axis, rotation, zoom;
* :mod:`sphsim.render.frames`      -- PNG frames with fixed colour limits, colour bar, scale bar,
  time label and sinks; ``--data`` npz; ``--jobs`` processes;
* :mod:`sphsim.render.movie`       -- H.264 MP4 of the frames (renders only missing ones);
* :mod:`sphsim.render.plot`        -- PNG plots of diagnostics.csv / a sweep's summary.csv;
* :mod:`sphsim.render.commands`    -- the Typer commands ``render``, ``movie``, ``plot``.

Nothing heavy is imported here, so ``import sphsim.render`` stays cheap.
"""
