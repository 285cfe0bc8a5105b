"""A NeRF system on nerfkern's ops, as parts with one protocol each.

Modules, each importing only those listed before it (and :mod:`nerfkern`):

* :mod:`~nerfkern.nerf.io` - atomic file writes (``write_json``, ``save_torch``);
* :mod:`~nerfkern.nerf.backend` - the one warp/torch switch: ``ops(backend)``, ``set_backend``;
* :mod:`~nerfkern.nerf.cameras` - pinhole cameras, rays, conventions;
* :mod:`~nerfkern.nerf.bounds` - scene boxes and per-ray bounds (``clip_to_box``, on the
  ``ray_aabb_intersect`` op);
* :mod:`~nerfkern.nerf.config` - one configuration per component (data, field, sampler,
  optimiser, losses, runtime), the presets composed of them, ``make_config`` (importing it
  imports no torch; its checks import the two modules above);
* :mod:`~nerfkern.nerf.data` - the one dataset type (``NeRFDataset``: per-image intrinsics, lens
  distortion, masks, points) and the Blender-format loader (``load_blender``, the box as ``aabb``);
* :mod:`~nerfkern.nerf.colmap` - COLMAP's sparse-model files, text and binary (numpy only);
* :mod:`~nerfkern.nerf.pointcloud` - point-cloud PLY files, ASCII and binary (numpy only);
* :mod:`~nerfkern.nerf.formats` - nerfstudio, COLMAP and LLFF captures, format detection, scene
  normalisation (``load_dataset``);
* :mod:`~nerfkern.nerf.metrics`, :mod:`~nerfkern.nerf.viz` - PSNR/SSIM; PNGs, depth colours, plots;
* :mod:`~nerfkern.nerf.rays` - ``Rays`` and ``Samples``, what flows from the rays to the renderer;
* :mod:`~nerfkern.nerf.fields` - the ``Field`` protocol: the NeRF MLP, the Instant-NGP field
  (with optional per-image appearance embeddings), the proposal density MLP;
* :mod:`~nerfkern.nerf.renderer` - compositing, and nothing else (``VolumeRenderer``, ``PassResult``);
* :mod:`~nerfkern.nerf.samplers` - the ``Sampler`` protocol, one file per sampler
  (hierarchical, occupancy grid, proposal);
* :mod:`~nerfkern.nerf.losses` - the training loss from typed outputs (``NeRFLoss``, ``LossTerms``);
* :mod:`~nerfkern.nerf.model` - ``NeRFModel`` (bounds -> sampler -> field -> renderer) and
  ``build_model``;
* :mod:`~nerfkern.nerf.runtime` - allocator tuning, the thread governor;
* :mod:`~nerfkern.nerf.evaluate` - test-split scores and images;
* :mod:`~nerfkern.nerf.train` - the ``Trainer`` (setup, ``next_batch``, ``step(batch)``, run,
  finish) and ``train``;
* :mod:`~nerfkern.nerf.shapes`, :mod:`~nerfkern.nerf.tracing`, :mod:`~nerfkern.nerf.scene` -
  the built-in scene: its objects, its ray tracer, its Blender-format writer;
  :mod:`~nerfkern.nerf.scene360` - the unbounded 360-degree scene; :mod:`~nerfkern.nerf.export` -
  the built-in scenes as COLMAP, nerfstudio and LLFF captures (also distorted).
"""
