"""gridrl: safe reinforcement learning for coordinated frequency and tie-line flow control."""

__version__ = "0.1.0"
