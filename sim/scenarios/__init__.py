"""Scenario suites: Euro NCAP (`ncap`), the paper's two cases (`paper`), hazard-free (`free`)."""

from .base import Scenario, Setup, kmh
from .free import free_suite
from .ncap import ncap_suite
from .paper import paper_suite

__all__ = ["SUITES", "Scenario", "Setup", "free_suite", "kmh", "ncap_suite", "paper_suite",
           "suite"]

SUITES = ("ncap", "paper", "free", "all")


def suite(name: str, *, seed: int = 0, full: bool = False) -> list[Scenario]:
    """The scenarios of a suite: ncap, paper, free or all."""
    if name == "ncap":
        return ncap_suite(full=full, seed=seed)
    if name == "paper":
        return paper_suite(seed=seed)
    if name == "free":
        return free_suite(seed=seed)
    if name == "all":
        return ncap_suite(full=full, seed=seed) + paper_suite(seed=seed) + free_suite(seed=seed)
    raise ValueError(f"unknown suite {name!r}; choose one of {', '.join(SUITES)}")
