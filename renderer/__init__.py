"""Tessera's renderer: a wavefront distribution ray tracer (numpy + numba + Embree).

No web or queue imports live here; the service calls this package.  The data flow,
one module per concept:

``scene``      the pydantic scene model (the JSON contract, JSON Schema, validation errors with JSON paths)
``assets``     resolving ``file`` / ``asset`` / ``data:`` references to local files
``compile``    scene -> flat arrays, the accelerator, compiled textures/volumes and the feature set
``accel``      closest-hit / any-hit over Embree triangles and float64 analytic primitives; the offset policy
               (its numba kernels are in ``accel_kernels``, imported on the first analytic query)
``camera``     pinhole and thin-lens rays
``sampling``   counter-based RNG keyed by (seed, pixel, sample, dimension); stratification; lobe warps
``integrator`` the wavefront loop and its stages (interaction, materials, direct light, spawning)
``lights``     the numba light-sampling + shading kernel
``surface``    the texture stage: mappings, footprints, lookups, bump mapping
``textures/``  image textures (MIP), procedural noise/turbulence/wood/marble, mappings, bump formulas
``volumes``    ray marching with OVER compositing
``adaptive``   uniform and adaptive pixel sampling (the supersampling-count image)
``tilerender`` ``render_tile(compiled, tile)`` for workers, ``render_tiles(compiled, tiles)`` for several tiles
               as one wavefront, ``render_pass`` for one progressive pass over tiles
``render``     ``render(scene)`` for whole images (batches of tiles, ``workers``' processes); re-exports the above
``film``, ``tiles``, ``imageio`` (OpenImageIO), ``meshes`` (OBJ), ``cli`` (``tessera render`` / ``demo``)
``reference/`` numpy versions of compiled stages, the tests' oracles (the texture stage)
``jit`` / ``aot`` / ``signatures``  the kernels' two ways to run (numba's JIT, compiled ahead of time) and the
               signatures file the build compiles (``buildkey``: which compiled modules the sources need)

Typical use::

    from renderer.scene import parse_scene
    from renderer.render import render
    film = render(parse_scene(open("scenes/classic.json").read()))
    film.rgb, film.samples, film.stats   # linear RGB, rays per pixel, ray counts by kind

Importing the package costs numpy and pydantic only: numba is imported on the
first wavefront that has something to intersect, OpenImageIO on the first image
read or write, Embree on the first triangle query.
"""
