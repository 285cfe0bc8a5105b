"""The folder that ``nerfkern run`` puts first on a program's ``PYTHONPATH``: its
``sitecustomize`` installs nerfkern's import hook (:mod:`nerfkern._hook`) when an interpreter
starts, so the program and every Python process it starts (data-loader workers,
``multiprocessing`` spawn, subprocesses) resolve the fronts named in ``NERFKERN_RUN_FRONTS``.
Not meant to be imported as a package; it is one so that installs and wheels carry it.
"""
