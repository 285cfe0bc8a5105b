"""nerfkern's microbenchmark suite, installed as ``nerfkern.bench``.

``python -m nerfkern.bench`` (or ``nerfkern bench``) runs it; see bench/README.md. Each
``bench_*`` module offers ``cases(quick, device)``: a list of dicts with ``name``, ``size``,
``fns`` (implementation label -> zero-argument callable: "warp", "torch eager",
"torch.compile", ...) and optionally ``bytes`` (the bytes the op must move), ``targets``
(target name -> bound) and ``interleave`` (a callable run, untimed, before each timed call).
"""
