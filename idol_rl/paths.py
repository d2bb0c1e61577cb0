"""Where this checkout keeps its configuration files."""

from __future__ import annotations

from pathlib import Path


def config_dir() -> Path:
    """The ``configs/`` folder of this checkout."""
    here = Path(__file__).resolve().parent.parent / "configs"
    if not here.is_dir():
        raise FileNotFoundError(f"idol-rl configuration folder not found at '{here}' (install with `pip install -e .`)")
    return here
