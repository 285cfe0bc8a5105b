"""A NeRF system on nerfkern's ops: data, model, renderer, training, evaluation, a built-in scene.

Modules, each importing only those listed before it (and :mod:`nerfkern`):

* :mod:`~nerfkern.nerf.io` - atomic file writes (``write_json``, ``save_torch``);
* :mod:`~nerfkern.nerf.backend` - the warp/torch switch: ``ops(backend)``;
* :mod:`~nerfkern.nerf.cameras` - pinhole cameras, rays, conventions;
* :mod:`~nerfkern.nerf.bounds` - scene boxes and per-ray bounds (``ray_aabb``);
* :mod:`~nerfkern.nerf.data` - the Blender-format loader (``load_blender``, the box as ``aabb``);
* :mod:`~nerfkern.nerf.metrics`, :mod:`~nerfkern.nerf.viz` - PSNR/SSIM; PNGs, depth colours, plots;
* :mod:`~nerfkern.nerf.model` - the NeRF MLP;
* :mod:`~nerfkern.nerf.renderer` - the hierarchical renderer and its typed results;
* :mod:`~nerfkern.nerf.config` - ``TrainConfig``, presets, ``make_config`` (no torch import);
* :mod:`~nerfkern.nerf.runtime` - allocator tuning, the thread governor;
* :mod:`~nerfkern.nerf.evaluate` - test-split scores and images;
* :mod:`~nerfkern.nerf.train` - the ``Trainer`` (setup, step, run, finish) and ``train``;
* :mod:`~nerfkern.nerf.shapes`, :mod:`~nerfkern.nerf.tracing`, :mod:`~nerfkern.nerf.scene` -
  the built-in scene: its objects, its ray tracer, its Blender-format writer.
"""
