"""The nerfacc release whose API :mod:`nerfkern.nerfacc` mirrors."""

__version__ = "0.5.3"
