"""The dashboard: a Viser web app that shows a bench live and steers it through the same
validated puts as any client (``plant/friction``, ``controller/params``, ``reference``).

``afcbench dashboard`` (:mod:`dashboard.command`) runs it; :class:`DashboardApp` is the
app, :class:`BenchModel` the bench as seen from the subscribers.
"""

from dashboard.app import DashboardApp, DashboardError, PortBusyError, start_viser
from dashboard.programmes import FrictionPreset, FrictionRange, ReferenceKind, friction_range, reference_programme
from dashboard.state import BenchModel, Trace

__all__ = [
    "BenchModel", "DashboardApp", "DashboardError", "FrictionPreset", "FrictionRange", "PortBusyError",
    "ReferenceKind", "Trace", "friction_range", "reference_programme", "start_viser",
]
