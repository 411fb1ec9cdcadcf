"""Errors of the graph layer; each subclasses ``ValueError``, so a caller that
refuses bad input with one ``except ValueError`` catches them all."""

from __future__ import annotations


class TopologyError(ValueError):
    """A communication graph is malformed, unbalanced or not strongly connected."""


class UnstableConsensusError(ValueError):
    """Consensus gains, graph and sub-step give a diverging iteration."""


class GainError(ValueError):
    """A consensus gain or sub-step is not a finite number in its range."""
