"""Built-in initial-condition generators (one per file); importing this package registers them."""
import importlib
import pkgutil

from sphsim.scenarios.base import REGISTRY, register, get_scenario, all_scenarios  # noqa: F401

for _m in pkgutil.iter_modules(__path__):
    if _m.name not in ("base", "placement"):
        importlib.import_module(f"{__name__}.{_m.name}")
