"""afcbench: a hardware-in-the-loop testbench for adaptive friction compensation.

The shared bottom layer (messages, key space, scenarios, references, links, recordings)
lives here; ``controller``, ``plant_emulator`` and ``dashboard`` build on it.
"""

from afcbench.errors import AfcbenchError, MessageError, RecordingError, ScenarioError, TransportError
from afcbench.reference import Reference
from afcbench.scenario import Scenario, load_scenario

__version__ = "0.1.0"

__all__ = [
    "AfcbenchError", "MessageError", "RecordingError", "Reference", "Scenario",
    "ScenarioError", "TransportError", "load_scenario", "__version__",
]
