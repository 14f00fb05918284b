"""The dashboard: a Viser web app that shows a bench live and steers it through the same
validated puts as any client (``plant/friction``, ``controller/params``, ``reference``).

``afcbench dashboard`` (:mod:`dashboard.command`) runs it; :class:`DashboardApp` is the
app, :class:`BenchModel` the bench as seen from the subscribers.
"""

import importlib
from typing import Any

# Imported on first use (PEP 562): `afcbench emulator` registers the dashboard's command
# without paying for viser at every start.
_EXPORTS = {
    "DashboardApp": "dashboard.app", "DashboardError": "dashboard.app", "PortBusyError": "dashboard.app",
    "start_viser": "dashboard.app", "FrictionPreset": "dashboard.programmes", "FrictionRange": "dashboard.programmes",
    "ReferenceKind": "dashboard.programmes", "friction_range": "dashboard.programmes",
    "reference_programme": "dashboard.programmes", "BenchModel": "dashboard.state", "Trace": "dashboard.state",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'dashboard' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = [
    "BenchModel", "DashboardApp", "DashboardError", "FrictionPreset", "FrictionRange", "PortBusyError",
    "ReferenceKind", "Trace", "friction_range", "reference_programme", "start_viser",
]
