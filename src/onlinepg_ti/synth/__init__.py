"""The labelled synthetic benchmark: procedural scenes, ray-cast RGB-D, noisy 2D priors, ground truth."""
from .writer import SynthOptions, synthesize

__all__ = ["SynthOptions", "synthesize"]
