"""Synthetic flights with exact ground truth: ``generate(out_dir, SimConfig(...)) -> SimSummary``."""

from .config import RIGS, SCENARIOS, SimConfig, SimSummary
from .flight import generate

__all__ = ["RIGS", "SCENARIOS", "SimConfig", "SimSummary", "generate"]
