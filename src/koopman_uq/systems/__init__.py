"""Dynamical systems, their RK4 discretisation, input signals and the paper's data sets."""

from koopman_uq.systems.base import ControlSystem, FunctionSystem, rk4_step, simulate
from koopman_uq.systems.datasets import paper_dataset, paper_test, random_dataset
from koopman_uq.systems.signals import square_wave, uniform_random
from koopman_uq.systems.vanderpol import VanDerPol

# name (as accepted by `koopman-uq simulate --system`) -> class
SYSTEMS = {"vanderpol": VanDerPol}

__all__ = ["SYSTEMS", "ControlSystem", "FunctionSystem", "VanDerPol", "paper_dataset", "paper_test",
           "random_dataset", "rk4_step", "simulate", "square_wave", "uniform_random"]
