"""The optional packages of the NAVSIM world (``pip install idol-rl[navsim]``).

The embedded highway world needs neither; importing :mod:`idol_rl.worlds.navsim` does not
import them either. A function that reads or writes a GeoPackage asks for them here and
gets an ImportError naming the missing package and the install command.
"""

from __future__ import annotations

import importlib
from types import ModuleType

#: module -> the distribution that provides it
PACKAGES = {"pyogrio": "pyogrio", "shapely": "shapely"}


def require(module: str) -> ModuleType:
    """Import ``module`` (one of :data:`PACKAGES`), or raise ImportError naming the package."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"the NAVSIM world needs the package '{PACKAGES.get(module, module)}' to read and write nuPlan "
            f"GeoPackage maps, and it is not installed ({err}); install the optional group: "
            f"pip install 'idol-rl[navsim]' (or: pip install {PACKAGES.get(module, module)})") from err
