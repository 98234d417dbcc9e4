"""companion: time-constrained UAV formation by track guidance (Suresh and Ratnoo)."""

__version__ = "0.1.0"
