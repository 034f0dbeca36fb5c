"""A physically based simulator of downward-looking AUV colour surveys, with ground truth.

The core is pure arrays: a boulder-field terrain and its albedo
(:mod:`~seacolour.simulate.terrain`), a lawnmower survey (:mod:`~seacolour.simulate.trajectory`)
and image formation (:mod:`~seacolour.simulate.render`: strobes, attenuation, vignetting,
backscatter, sensor noise; or Eq. 7 of Bryson et al. exactly; and, for the ``field`` preset,
unequal reflector strobes, sunlight, marine snow and auto-exposure). :func:`simulate_survey`
writes it out as a survey folder (the contract of :mod:`seacolour.survey`), with an imperfect
reconstruction where asked (pose errors, a smoothed, coarser or noisy mesh), and
``<out>-truth``.
"""

from seacolour.simulate.params import PRESETS, SimulationParams
from seacolour.simulate.writer import SimulationResult, simulate_survey, truth_dir

__all__ = ["PRESETS", "SimulationParams", "SimulationResult", "simulate_survey", "truth_dir"]
