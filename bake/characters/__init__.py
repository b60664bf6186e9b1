"""Character AO: ellipsoids on primary bones and the unit sphere's zonal-harmonics table (the
`character_ao` stage), and the run-time functions that read them: `load`, `ao`, `self_ao`,
`field_values` (the same occlusion in the AO-field encoding, to compose with `bake.fields`), and
`occlusion.occlusion` for one ellipsoid."""
from .ellipsoids import Ellipsoid
from .occlusion import MAPPINGS, ao, field_values, self_ao
from .stage import load

__all__ = ["Ellipsoid", "MAPPINGS", "ao", "field_values", "load", "self_ao"]
