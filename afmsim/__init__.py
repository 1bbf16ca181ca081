"""afmsim: a physics-based tapping-mode AFM plant for z-axis controller design.

The MuJoCo model (stage, scanner, sample, cantilever) with a C tip-sample force
plugin, stepped from the controller at the servo rate.
"""

from afmsim.plant import Measurement, Parameter, Plant, PlantBatch
from afmsim.samples import HeightMap, flat, grating, load_height_map, sinusoid, step

__all__ = [
    "HeightMap", "Measurement", "Parameter", "Plant", "PlantBatch", "flat", "grating",
    "load_height_map", "sinusoid", "step",
]
