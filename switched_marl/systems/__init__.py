"""Switched systems: the card format, the model and the one simulator."""

from switched_marl.systems.card import CardError, load_card, parse_card
from switched_marl.systems.simulator import Simulator
from switched_marl.systems.system import Cell, Region, SwitchedSystem

__all__ = [
    "CardError",
    "Cell",
    "Region",
    "Simulator",
    "SwitchedSystem",
    "load_card",
    "parse_card",
]
