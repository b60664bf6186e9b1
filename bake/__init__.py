"""conviction-bake: offline AO and visibility baking for game levels (after Hill, GDC 2010)."""

__version__ = "0.1.0"
