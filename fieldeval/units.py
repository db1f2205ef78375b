"""Unit constants (docs/conventions.md: integer nanoseconds in tables, Pa in logs, l/min flows)."""

from __future__ import annotations

#: Nanoseconds per second.
NS = 1_000_000_000
#: Pascal per psi (1 lbf / in^2, exact from the definitions of the pound and the inch).
PA_PER_PSI = 6894.757293168361
#: l/min per m^3/s.
LPM_PER_M3_S = 60_000.0
