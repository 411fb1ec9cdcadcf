"""Errors raised by flowswarm; each subclasses the builtin it refines."""

from __future__ import annotations

from topologies.errors import GainError, TopologyError, UnstableConsensusError

__all__ = [
    "ConfigError", "EstimateError", "FlowTooStrongError", "GainError", "ShapeError",
    "TopologyError", "UnstableConsensusError",
]


class ConfigError(ValueError):
    """A run file, preset or command-line value is invalid."""


class ShapeError(ValueError):
    """An array does not have the shape the run expects.

    The message names the expected and the actual shape.
    """

    def __init__(self, what: str, expected: tuple[int, ...] | str,
                 actual: tuple[int, ...]) -> None:
        super().__init__(f"{what}: expected shape {expected}, got {tuple(actual)}")
        self.expected = expected
        self.actual = tuple(actual)


class FlowTooStrongError(ValueError):
    """A flowfield reaches ``|f| >= 1`` somewhere in the domain."""


class EstimateError(ArithmeticError):
    """An information matrix lost positive definiteness or a value is non-finite."""
