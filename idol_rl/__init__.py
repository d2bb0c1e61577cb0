"""idol-rl: a TorchRL-based reward-learning framework for the IDOL driving planner."""

__version__ = "0.1.0"
