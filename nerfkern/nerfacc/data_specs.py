"""nerfacc's ``data_specs``: :class:`RayIntervals` and :class:`RaySamples` (nerfkern's types,
same fields)."""

from nerfkern.data_specs import RayIntervals, RaySamples

__all__ = ["RayIntervals", "RaySamples"]
