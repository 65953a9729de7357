"""abs-bench: a CAN hardware-in-the-loop bench emulator for anti-lock braking.

The shared package: physics, parameters, scenarios, the DBC codec with E2E protection, bus
opening and metrics. Both the plant emulator and the ECU application import it; neither imports
the other.
"""

__version__ = "0.1.0"
