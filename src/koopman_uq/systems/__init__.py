"""Dynamical systems, their RK4 discretisation, input signals and the paper's data sets."""

from koopman_uq.systems.base import ControlSystem, FunctionSystem, rk4_step, simulate
from koopman_uq.systems.cartpole import CartPole
from koopman_uq.systems.datasets import paper_dataset, paper_test, random_dataset
from koopman_uq.systems.lorenz import Lorenz
from koopman_uq.systems.quadrotor import PlanarQuadrotor
from koopman_uq.systems.registry import SYSTEMS, make_system, system_from_record, system_record
from koopman_uq.systems.signals import square_wave, uniform_random
from koopman_uq.systems.user import load_function_system
from koopman_uq.systems.vanderpol import VanDerPol

__all__ = ["SYSTEMS", "CartPole", "ControlSystem", "FunctionSystem", "Lorenz", "PlanarQuadrotor",
           "VanDerPol", "load_function_system", "make_system", "paper_dataset", "paper_test",
           "random_dataset", "rk4_step", "simulate", "square_wave", "system_from_record", "system_record",
           "uniform_random"]
