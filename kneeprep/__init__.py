"""kneeprep: specimen-specific knee models from images to validated simulations."""
__version__ = "0.1.0"
